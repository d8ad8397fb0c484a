#!/bin/bash
# Usage: SHARDS=8 SUITE=generalization POLICY=scripted deploy/slurm/submit.sh
# Submits SHARDS array tasks and a merge job that runs once all of them succeeded.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
export SHARDS="${SHARDS:-8}"
# The jobs read the assets of the checkout this launcher is in (unless H2R_ASSETS says otherwise):
# a binary whose build cache another clone filled may otherwise look for them in that clone.
export H2R_ASSETS="${H2R_ASSETS:-$(cd "$here/../../assets" && pwd)}"
jid=$(sbatch --parsable --export=ALL --array=1-"$SHARDS" "$here/eval_shards.sbatch")
sbatch --export=ALL --dependency=afterok:"$jid" "$here/merge.sbatch"
echo "submitted shards as job $jid (1-$SHARDS) and the merge after them"
