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
checkpoint_runs ctl_retarget h2r_15k_ctl h2r_knn_15k_ctl "$ck"
# The basic, generalization and their ceiling runs are kept by the paper tables.
kept_elsewhere=docs/paper_tables
checkpoint_reports docs/h2r_15k_report ctl_retarget h2r_15k_ctl h2r_knn_15k_ctl
