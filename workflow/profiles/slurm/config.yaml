# A SLURM cluster (snakemake-executor-plugin-slurm): a job per rule, a GPU per NeRF, time limits
# (runtime, minutes) per rule. Set the account/partition for the site, e.g.
#   snakemake ... --profile workflow/profiles/slurm --default-resources slurm_account=lab slurm_partition=cpu
executor: slurm
jobs: 100
keep-going: true
rerun-incomplete: true
printshellcmds: true
latency-wait: 60
retries: 1
default-resources:
  mem_mb: 4000
  runtime: 30
set-resources:
  train_nerf:
    gpu: 1
    runtime: 60
    mem_mb: 16000
    slurm_partition: gpu
  mesh:
    runtime: 30
    mem_mb: 16000
  frames:
    runtime: 60
config:
  - gpu_per_nerf=1
