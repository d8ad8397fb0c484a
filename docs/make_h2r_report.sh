#!/usr/bin/env bash
# Rebuilds docs/h2r_report/: the committed Human2Robot checkpoint (assets/checkpoints/h2r_cpu) as
# `h2r` and `h2r-knn`, with the privileged `retarget` reference as the ceiling, on every suite's
# committed episode set (seed 0, 20 episodes per row), on the held-out seed 300, and the human-video
# controls. Each run goes to runs/<name> and resumes if interrupted; finished runs are kept, so a
# second call only re-renders, and so are the committed results of runs whose checkpoint and
# episodes have not changed (docs/runs.sh; the seed-300 and first-5 runs, whose episodes are not a
# committed file, are scored again). On this 2-core machine the learned runs take about 2 hours in
# all (2 workers; docs/h2r_report/README.md gives each run's wall time and reads the results).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
ck=assets/checkpoints/h2r_cpu
kept_dir=docs/h2r_report
source docs/runs.sh
for suite in basic generalization long_horizon writing; do
  run "retarget_$suite" - "$suite" --suite "$suite" --policy retarget --no-render
  run "h2r_$suite" "$ck" "$suite" --suite "$suite" --policy h2r --checkpoint "$ck"
  run "h2r_knn_$suite" "$ck" "$suite" --suite "$suite" --policy h2r-knn --checkpoint "$ck"
done
run retarget_basic_s300 - basic_s300 --suite basic --seed 300 --policy retarget --no-render
run h2r_basic_s300 "$ck" @runs/retarget_basic_s300 --suite basic --seed 300 --policy h2r --checkpoint "$ck"
run h2r_knn_basic_s300 "$ck" @runs/retarget_basic_s300 --suite basic --seed 300 --policy h2r-knn --checkpoint "$ck"
# The other-task control on the first 5 episodes of every basic row (35 episodes).
# (The reference on the same 35, seconds, is the witness of their episode set for reusing the run.)
run retarget_basic_first5 - basic_first5 --suite basic --episodes 5 --policy retarget --no-render
run h2r_basic_othertask5 "$ck" @runs/retarget_basic_first5 --suite basic --episodes 5 --policy h2r --checkpoint "$ck" --human-video other-task
run h2r_long_horizon_nextep "$ck" long_horizon --suite long_horizon --policy h2r --checkpoint "$ck" --human-video next-episode
# The designated-object control: which cube is meant is drawn per episode; own and next video.
run retarget_controls - controls --suite controls --policy retarget --no-render
run h2r_controls "$ck" controls --suite controls --policy h2r --checkpoint "$ck"
run h2r_controls_nextep "$ck" controls --suite controls --policy h2r --checkpoint "$ck" --human-video next-episode

out=docs/h2r_report
# The generated files only (README.md, the written account of these runs, stays).
rm -rf "$out/heldout_s300" "$out/controls" "$out"/results-*.json "$out"/report.* "$out"/chart.*
mkdir -p "$out/heldout_s300" "$out/controls"
report "$out" h2r_basic h2r_knn_basic retarget_basic h2r_generalization h2r_knn_generalization \
  retarget_generalization h2r_long_horizon h2r_knn_long_horizon retarget_long_horizon h2r_writing \
  h2r_knn_writing retarget_writing
report "$out/heldout_s300" h2r_basic_s300 h2r_knn_basic_s300 retarget_basic_s300
report "$out/controls" h2r_basic h2r_basic_othertask5 h2r_long_horizon h2r_long_horizon_nextep \
  h2r_controls h2r_controls_nextep retarget_controls
