#!/usr/bin/env bash
# Rebuilds docs/h2r_report/: the committed Human2Robot checkpoint (assets/checkpoints/h2r_cpu) as
# `h2r` and `h2r-knn`, with the privileged `retarget` reference as the ceiling, on every suite's
# committed episode set (seed 0, 20 episodes per row), on the held-out seed 300, and the human-video
# controls. Each run goes to runs/<name> and resumes if interrupted; finished runs are kept, so a
# second call only re-renders, and so are the committed results of runs whose checkpoint and
# episodes have not changed (docs/runs.sh; the seed-300 and first-5 runs, whose episodes are not a
# committed file, by the hash of the reference's run on them, which takes seconds). On this 2-core machine the learned runs take about 2 hours in
# all (2 workers; docs/h2r_report/README.md gives each run's wall time and reads the results).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
ck=assets/checkpoints/h2r_cpu
kept_dir=docs/h2r_report
source docs/runs.sh
checkpoint_runs retarget h2r h2r_knn "$ck"
checkpoint_reports docs/h2r_report retarget h2r h2r_knn
