# Per visit: the structure map, plants, graph, traversability, plan, and the frames of each plant.


def survey_bag(wc):
    return VISITS[wc.v]["survey"]


rule map:
    input: survey_bag
    output: f"{W}/{{v}}/map.ply"
    log: f"{W}/logs/map/{{v}}.log"
    threads: 2
    resources: mem_mb=4000, runtime=30
    shell: "{PHENO} map {input} -o {output} --preview {W}/{wildcards.v}/map.png -q > {log} 2>&1"


rule detect:
    input: rules.map.output
    output: f"{W}/{{v}}/instances.json"
    log: f"{W}/logs/detect/{{v}}.log"
    threads: 2
    resources: mem_mb=4000, runtime=30
    shell: "{PHENO} detect {input} -o {output} --preview {W}/{wildcards.v}/instances.png -q > {log} 2>&1"


rule eval_detect:
    input: rules.detect.output
    output: f"{W}/{{v}}/detect_eval.json"
    log: f"{W}/logs/eval_detect/{{v}}.log"
    params: truth=lambda wc: VISITS[wc.v]["truth"]
    resources: mem_mb=1000, runtime=10
    shell: "{PHENO} eval detect {input} --truth {params.truth} -o {output} -q > {log} 2>&1"


rule graph:
    input: rules.detect.output
    output: f"{W}/{{v}}/graph.json"
    log: f"{W}/logs/graph/{{v}}.log"
    resources: mem_mb=1000, runtime=10
    shell: "{PHENO} graph {input} -o {output} --preview {W}/{wildcards.v}/graph.png -q > {log} 2>&1"


rule traverse:
    input: rules.map.output
    output: f"{W}/{{v}}/traverse.npz"
    log: f"{W}/logs/traverse/{{v}}.log"
    threads: 2
    resources: mem_mb=4000, runtime=30
    shell:
        "{PHENO} traverse {input} -o {output} --obstacles {W}/{wildcards.v}/obstacles.geojson "
        "--preview {W}/{wildcards.v}/traverse.png -q > {log} 2>&1"


rule plan:
    input: graph=rules.graph.output, traverse=rules.traverse.output
    output: f"{W}/{{v}}/plan.json"
    log: f"{W}/logs/plan/{{v}}.log"
    resources: mem_mb=2000, runtime=30
    shell:
        "{PHENO} plan {input.graph} --traverse {input.traverse} --all -o {output} --baseline "
        "--bag {W}/{wildcards.v}/plan.bag {SITE} -q > {log} 2>&1"


# The plant ids are known only once the frames are cut: a checkpoint. Each plant's frames are
# posed here too (seconds a plant), so the folder is complete when the checkpoint ends.
checkpoint frames:
    input: bag=lambda wc: VISITS[wc.v]["phenotyping"], instances=rules.detect.output
    output: directory(f"{W}/{{v}}/plants")
    log: f"{W}/logs/frames/{{v}}.log"
    params: max_frames=config.get("max_frames", 60)
    threads: 1
    resources: mem_mb=4000, runtime=60
    shell:
        """
        ({PHENO} extract-frames {input.bag} -o {output} --instances {input.instances} \
            --max-frames {params.max_frames} {SITE} -q
        for p in {output}/plant_*; do {PHENO} pose $p -q; done) > {log} 2>&1
        """


rule scene:
    input:
        map=rules.map.output, instances=rules.detect.output,
        meshes=lambda wc: plant_outputs(wc.v, "mesh/plant_{p}/traits.json"),
    output: f"{W}/{{v}}/scene/scene.json"
    log: f"{W}/logs/scene/{{v}}.log"
    resources: mem_mb=4000, runtime=30
    shell:
        "{PHENO} scene --map {input.map} --instances {input.instances} --meshes {W}/{wildcards.v}/mesh "
        "--nerfs {W}/{wildcards.v}/nerf -o {W}/{wildcards.v}/scene -q > {log} 2>&1"
