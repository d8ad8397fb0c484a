#!/bin/bash
# One shard of an h2r evaluation per array task. Submit with deploy/slurm/submit.sh, which chains
# the merge step after all shards. Every shard resumes on requeue (--resume), so preemption loses at
# most the episode in flight.
#SBATCH --job-name=h2r-eval
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --output=h2r-eval-%A_%a.log
set -euo pipefail
: "${H2R:=h2r}"                 # the h2r binary (e.g. target/release/h2r)
: "${SUITE:=basic}"
: "${POLICY:=scripted}"
: "${SEED:=0}"
: "${RUN_DIR:=runs/${SUITE}-${POLICY}-seed${SEED}}"
: "${SHARDS:?set SHARDS to the array size (submit.sh does)}"
: "${H2R_EVAL_ARGS:=}"          # more `h2r eval` flags, e.g. "--episodes 4 --no-render"
i="${SLURM_ARRAY_TASK_ID:?run as an array job: sbatch --array=1-N}"
"$H2R" eval --suite "$SUITE" --policy "$POLICY" --seed "$SEED" \
  --workers "${SLURM_CPUS_PER_TASK:-1}" --shard "$i/$SHARDS" --resume \
  --out "$RUN_DIR/shard-$i" $H2R_EVAL_ARGS
