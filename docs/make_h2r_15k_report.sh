#!/usr/bin/env bash
# Rebuilds docs/h2r_15k_report/: the best-scoring Human2Robot decoder so far,
# assets/checkpoints/h2r_cpu_15k (trained on the datasets generated again under the arm
# controller's fix), as `h2r` on every suite's committed episode set (seed 0, 20 episodes per
# row), on the held-out seed 300 and in the human-video controls, beside the privileged `retarget`
# reference scored under the same fix (the ceiling), and as `h2r-knn` through its index
# (index.json, built by `h2r train index` from its training set data/ctl_train_s100: generate it
# first, docs/datasets.md). The committed checkpoint's full report (h2r_cpu, before the fix) stays in
# docs/h2r_report/. Runs go to runs/<name>, resume if interrupted, and reuse the committed results
# under docs/ (docs/runs.sh) while their checkpoint and episodes are unchanged; the basic and
# generalization runs are the paper tables' (docs/make_paper_tables.sh). About 100 minutes of
# scoring for the `h2r` runs on this 2-core machine with nothing reused, and about 53 more for the
# `h2r-knn` ones (docs/h2r_15k_report/README.md); with the committed results reused, a fresh
# machine scores only the references' seconds.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
ck=assets/checkpoints/h2r_cpu_15k
kept_dir=docs
source docs/runs.sh
for suite in basic generalization long_horizon writing; do
  run "ctl_retarget_$suite" - "$suite" --suite "$suite" --policy retarget --no-render
  run "h2r_15k_ctl_$suite" "$ck" "$suite" --suite "$suite" --policy h2r --checkpoint "$ck"
  run "h2r_knn_15k_ctl_$suite" "$ck" "$suite" --suite "$suite" --policy h2r-knn --checkpoint "$ck"
done
run ctl_retarget_basic_s300 - basic_s300 --suite basic --seed 300 --policy retarget --no-render
run h2r_15k_ctl_basic_s300 "$ck" @runs/ctl_retarget_basic_s300 --suite basic --seed 300 --policy h2r --checkpoint "$ck"
run h2r_knn_15k_ctl_basic_s300 "$ck" @runs/ctl_retarget_basic_s300 --suite basic --seed 300 --policy h2r-knn --checkpoint "$ck"
# The designated-object control (which cube is meant is drawn per episode): own and next video.
run ctl_retarget_controls - controls --suite controls --policy retarget --no-render
run h2r_15k_ctl_controls "$ck" controls --suite controls --policy h2r --checkpoint "$ck"
run h2r_15k_ctl_controls_nextep "$ck" controls --suite controls --policy h2r --checkpoint "$ck" \
  --human-video next-episode
# The other-task control on the first 5 episodes of every basic row (35 episodes), and the
# long-horizon tasks shown the next episode's video.
# (The reference on the same 35, seconds, is the witness of their episode set for reusing the run.)
run ctl_retarget_basic_first5 - basic_first5 --suite basic --episodes 5 --policy retarget --no-render
run h2r_15k_ctl_basic_othertask5 "$ck" @runs/ctl_retarget_basic_first5 --suite basic --episodes 5 --policy h2r \
  --checkpoint "$ck" --human-video other-task
run h2r_15k_ctl_long_horizon_nextep "$ck" long_horizon --suite long_horizon --policy h2r \
  --checkpoint "$ck" --human-video next-episode

out=docs/h2r_15k_report
# The generated files only (README.md, the written account of these runs, stays).
rm -rf "$out/heldout_s300" "$out/controls" "$out"/results-*.json "$out"/report.* "$out"/chart.*
mkdir -p "$out/heldout_s300" "$out/controls"
# The basic, generalization and their ceiling runs are kept by the paper tables.
kept_elsewhere=docs/paper_tables
report "$out" h2r_15k_ctl_basic h2r_knn_15k_ctl_basic ctl_retarget_basic h2r_15k_ctl_generalization \
  h2r_knn_15k_ctl_generalization ctl_retarget_generalization h2r_15k_ctl_long_horizon \
  h2r_knn_15k_ctl_long_horizon ctl_retarget_long_horizon h2r_15k_ctl_writing \
  h2r_knn_15k_ctl_writing ctl_retarget_writing
report "$out/heldout_s300" h2r_15k_ctl_basic_s300 h2r_knn_15k_ctl_basic_s300 ctl_retarget_basic_s300
report "$out/controls" h2r_15k_ctl_basic h2r_15k_ctl_basic_othertask5 h2r_15k_ctl_long_horizon \
  h2r_15k_ctl_long_horizon_nextep h2r_15k_ctl_controls h2r_15k_ctl_controls_nextep \
  ctl_retarget_controls
