#!/usr/bin/env bash
# A local stand-in for scancel: stop the jobs submit.sh started (by their process ids).
spool=${PHENO_CLUSTER_SPOOL:-.snakemake/cluster-generic}
for id in "$@"; do
  [[ -f "$spool/$id.pid" ]] && kill -- "$(cat "$spool/$id.pid")" 2>/dev/null || true
done
