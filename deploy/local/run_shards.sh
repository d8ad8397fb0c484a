#!/bin/bash
# Runs an evaluation as N local processes (one shard each) and merges them; the merged folder is
# identical to a single run's. Usage: deploy/local/run_shards.sh N OUT [h2r eval flags...]
# e.g.   deploy/local/run_shards.sh 3 runs/basic --suite basic --no-render
set -euo pipefail
n="${1:?number of shards}"; out="${2:?output folder}"; shift 2
h2r="${H2R:-h2r}"
pids=()
for i in $(seq 1 "$n"); do
  "$h2r" eval "$@" --shard "$i/$n" --resume --out "$out/shard-$i" > "$out.shard-$i.log" 2>&1 &
  pids+=($!)
done
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
if [ "$status" != 0 ]; then echo "a shard failed; see $out.shard-*.log (rerun this command to resume)" >&2; exit 1; fi
"$h2r" merge "$out"/shard-* --out "$out/merged"
