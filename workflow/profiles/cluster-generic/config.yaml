# The cluster path exercised without a cluster: Snakemake's generic cluster executor submits every
# job script through submit.sh (which runs it in the background, as a scheduler would) and polls
# status.sh, so job scripts, submission and status are real. `make season-cluster` uses it.
executor: cluster-generic
cluster-generic-submit-cmd: "workflow/profiles/cluster-generic/submit.sh {resources.runtime}"
cluster-generic-status-cmd: "workflow/profiles/cluster-generic/status.sh"
cluster-generic-cancel-cmd: "workflow/profiles/cluster-generic/cancel.sh"
jobs: 2
keep-going: true
rerun-incomplete: true
printshellcmds: true
latency-wait: 5
max-status-checks-per-second: 2
default-resources:
  mem_mb: 2000
  runtime: 30
