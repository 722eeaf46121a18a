#!/usr/bin/env bash
# A local stand-in for sacct: running | success | failed for a job id from submit.sh.
set -euo pipefail
spool=${PHENO_CLUSTER_SPOOL:-.snakemake/cluster-generic}
id=$1
if [[ -f "$spool/$id.rc" ]]; then
  if [[ "$(cat "$spool/$id.rc")" == 0 ]]; then echo success; else echo failed; fi
elif [[ -f "$spool/$id.pid" ]] && kill -0 "$(cat "$spool/$id.pid")" 2>/dev/null; then
  echo running
elif [[ -f "$spool/$id.pid" ]]; then
  sleep 1  # finished between the two checks: its status file is being written
  if [[ -f "$spool/$id.rc" && "$(cat "$spool/$id.rc")" == 0 ]]; then echo success; else echo failed; fi
else
  echo failed
fi
