#!/usr/bin/env bash
# Rebuilds docs/example_report/: the two reference policies (scripted, retarget) on the committed
# basic and generalization episode sets (20 episodes per row), reported side by side in the paper's
# Table 1 / Table 2 layout. Both read simulator state, not images, so the runs skip rendering
# (--no-render); their results are the same with rendering on.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
runs="$(mktemp -d)"
for policy in scripted retarget; do
  for suite in basic generalization; do
    scripts/h2r eval --suite "$suite" --policy "$policy" --workers 2 --no-render --out "$runs/$policy-$suite"
  done
done
rm -rf docs/example_report
mkdir -p docs/example_report
(cd "$runs" && "$root/scripts/h2r" report scripted-basic retarget-basic scripted-generalization \
  retarget-generalization --out "$root/docs/example_report")
for run in scripted-basic retarget-basic scripted-generalization retarget-generalization; do
  cp "$runs/$run/results.json" "docs/example_report/results-$run.json"
done
