#!/bin/bash
# Combines the shards of deploy/slurm/eval_shards.sbatch into $RUN_DIR/merged (results.json,
# episodes.jsonl, report.md, chart.png): identical to what one unsharded run would write.
#SBATCH --job-name=h2r-merge
#SBATCH --cpus-per-task=1
#SBATCH --time=00:10:00
#SBATCH --output=h2r-merge-%j.log
set -euo pipefail
: "${H2R:=h2r}"
: "${SUITE:=basic}"
: "${POLICY:=scripted}"
: "${SEED:=0}"
: "${RUN_DIR:=runs/${SUITE}-${POLICY}-seed${SEED}}"
"$H2R" merge "$RUN_DIR"/shard-* --out "$RUN_DIR/merged"
