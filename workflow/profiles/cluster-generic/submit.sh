#!/usr/bin/env bash
# A local stand-in for sbatch: run the job script in the background, print its job id, and keep
# its exit status where status.sh finds it. Usage (from Snakemake): submit.sh RUNTIME_MIN JOBSCRIPT
set -euo pipefail
runtime_min=$1
jobscript=${!#}
spool=${PHENO_CLUSTER_SPOOL:-.snakemake/cluster-generic}
mkdir -p "$spool"
id="job$(date +%s%N)"
echo "$jobscript" > "$spool/$id.script"
# the time limit a scheduler would enforce: the rule's runtime (minutes); its own session, so that
# cancel.sh stops the job's whole process group as scancel would
setsid nohup bash -c "timeout $((runtime_min * 60)) bash '$jobscript' > '$spool/$id.out' 2>&1; echo \$? > '$spool/$id.rc.tmp'; mv '$spool/$id.rc.tmp' '$spool/$id.rc'" \
  > /dev/null 2>&1 &
echo $! > "$spool/$id.pid"
echo "$id"
