# The season: each visit matched to the farm registry in date order, then the trait series.


def previous_registry(wc):
    k = ORDER.index(wc.v)
    return [] if k == 0 else [f"{W}/registry/{ORDER[k - 1]}.json"]


rule match:
    input:
        instances=rules.detect.output, map=rules.map.output, registry=previous_registry,
        reference_map=f"{W}/{ORDER[0]}/map.ply",
    output: matched=f"{W}/{{v}}/matched.json", registry=f"{W}/registry/{{v}}.json"
    log: f"{W}/logs/match/{{v}}.log"
    params:
        registry=lambda wc, input: input.registry[0] if input.registry else f"{W}/registry/{wc.v}.json",
        date=lambda wc: VISITS[wc.v].get("date", ""),
    resources: mem_mb=4000, runtime=10
    shell:
        "{PHENO} match {input.instances} --registry {params.registry} --registry-out {output.registry} "
        "-o {output.matched} --map {input.map} --visit {wildcards.v} --date '{params.date}' {SITE} -q > {log} 2>&1"


def season_inputs(wc):
    out = [f"{W}/{v}/matched.json" for v in ORDER]
    for v in ORDER:
        out += plant_outputs(v, "mesh/plant_{p}/traits.json")
        if VISITS[v].get("truth"):
            out += plant_outputs(v, "mesh/plant_{p}.eval.json")
    return out


rule season:
    input: season_inputs
    output: f"{W}/season/season.csv"
    log: f"{W}/logs/season.log"
    resources: mem_mb=2000, runtime=10
    shell: "{PHENO} season {ORDER_DIRS} -o {W}/season -q > {log} 2>&1"
