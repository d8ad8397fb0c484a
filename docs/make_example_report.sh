#!/usr/bin/env bash
# Rebuilds docs/example_report/: the scripted policy on the committed basic and generalization
# episode sets (20 episodes per row), reported side by side in the paper's Table 1 / Table 2 layout.
# The scripted policy reads simulator state, not images, so the runs skip rendering (--no-render);
# its results are the same with rendering on.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
runs="$(mktemp -d)"
for suite in basic generalization; do
  scripts/h2r eval --suite "$suite" --policy scripted --workers 2 --no-render --out "$runs/$suite"
done
rm -rf docs/example_report
mkdir -p docs/example_report
(cd "$runs" && "$root/scripts/h2r" report basic generalization --out "$root/docs/example_report")
for suite in basic generalization; do
  cp "$runs/$suite/results.json" "docs/example_report/results-$suite.json"
done
