# Per plant, fanned out after the frames checkpoint: a NeRF (a GPU on a cluster) and its mesh.


def plants_of(v):
    """The plants of visit ``v`` with at least MIN_VIEWS posed frames (known after the checkpoint)."""
    folder = Path(checkpoints.frames.get(v=v).output[0])
    ids = []
    for p in sorted(folder.glob("plant_*")):
        images = p / "images"
        if (p / "transforms.json").exists() and images.is_dir() and len(list(images.iterdir())) >= MIN_VIEWS:
            ids.append(p.name.split("_", 1)[1])
    return ids


def plant_outputs(v, pattern):
    return [f"{W}/{v}/" + pattern.format(p=p) for p in plants_of(v)]


rule train_nerf:
    input: frames=f"{W}/{{v}}/plants", instances=rules.detect.output
    output: directory(f"{W}/{{v}}/nerf/plant_{{plant}}")
    log: f"{W}/logs/train_nerf/{{v}}_plant_{{plant}}.log"
    params:
        preset=config.get("nerf_preset", "cpu"), steps=config.get("nerf_steps", 600),
        downscale=config.get("nerf_downscale", 1),
    threads: 2
    resources: mem_mb=8000, runtime=60, gpu=int(config.get("gpu_per_nerf", 0))
    shell:
        "{PHENO} train-nerf {input.frames}/plant_{wildcards.plant}/transforms.json -o {output} "
        "--preset {params.preset} --steps {params.steps} --downscale {params.downscale} --threads {threads} --instances {input.instances} "
        "--plant {wildcards.plant} -q > {log} 2>&1"


rule mesh:
    input: nerf=rules.train_nerf.output, instances=rules.detect.output, map=rules.map.output
    output: f"{W}/{{v}}/mesh/plant_{{plant}}/traits.json"
    log: f"{W}/logs/mesh/{{v}}_plant_{{plant}}.log"
    params:
        resolution=config.get("mesh_resolution", 192), texture=config.get("texture_size", 1024),
    threads: 2
    resources: mem_mb=8000, runtime=30
    shell:
        "{PHENO} mesh {input.nerf} -o {W}/{wildcards.v}/mesh/plant_{wildcards.plant} "
        "--instances {input.instances} --plant {wildcards.plant} --map {input.map} "
        "--resolution {params.resolution} --texture-size {params.texture} -q > {log} 2>&1"


rule eval_mesh:
    input: rules.mesh.output
    output: f"{W}/{{v}}/mesh/plant_{{plant}}.eval.json"
    log: f"{W}/logs/eval_mesh/{{v}}_plant_{{plant}}.log"
    params: truth=lambda wc: VISITS[wc.v]["truth"]
    resources: mem_mb=2000, runtime=10
    shell:
        "{PHENO} eval mesh {W}/{wildcards.v}/mesh/plant_{wildcards.plant} --truth {params.truth} "
        "-o {output} -q > {log} 2>&1"
