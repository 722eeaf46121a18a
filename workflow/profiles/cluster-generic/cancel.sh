#!/usr/bin/env bash
# A local stand-in for scancel: stop the jobs submit.sh started (each in its own session).
spool=${PHENO_CLUSTER_SPOOL:-.snakemake/cluster-generic}
for id in "$@"; do
  # the job runs in its own session (setsid in submit.sh): end every process of that session
  [[ -f "$spool/$id.pid" ]] && pkill -TERM -s "$(cat "$spool/$id.pid")" 2>/dev/null || true
done
