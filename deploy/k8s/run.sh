#!/bin/bash
# Runs the sharded evaluation and then the merge on the current kubectl context.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
kubectl apply -f "$here/eval-shards.yaml"
kubectl wait --for=condition=complete --timeout=24h job/h2r-eval-shards
kubectl apply -f "$here/merge.yaml"
kubectl wait --for=condition=complete --timeout=1h job/h2r-eval-merge
kubectl logs job/h2r-eval-merge
