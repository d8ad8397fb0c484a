#!/usr/bin/env bash
# Rebuilds docs/paper_tables/: the paper's Table 1 and Table 2 with every method that has a
# committed checkpoint here, each scored on the committed `basic` and `generalization` episode sets
# (seed 0, 20 episodes per row), the privileged `retarget` reference as the ceiling, and the
# agreement with the paper's figures (Pearson r, MMRV, pairwise orderings). Each run goes to
# runs/<name> and resumes if interrupted; finished runs are kept (the names are those of
# docs/make_h2r_report.sh, so runs made there are reused), and so are the committed results of
# runs whose checkpoint and episodes have not changed (docs/runs.sh). A method without its checkpoint is
# listed as not run. docs/paper_tables/README.md reads the results.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
kept_dir=docs/paper_tables
source docs/runs.sh
# policy name, run-name prefix, checkpoint (Table 1's order of methods).
methods=(
  "dp dp assets/checkpoints/dp_cpu"
  "xskill xskill assets/checkpoints/xskill_cpu"
  "vpp vpp assets/checkpoints/vpp_cpu"
  "ad-human ad_human assets/checkpoints/ad_human_cpu"
  "h2r-no-pretrain h2r_no_pretrain assets/checkpoints/h2r_no_pretrain_cpu"
  "h2r-knn h2r_knn assets/checkpoints/h2r_cpu"
  "h2r h2r assets/checkpoints/h2r_cpu"
  # Further runs, after the paper's methods (the report's agreement reads each method's first):
  # DP trained again under another seed (`--seed 6`), for the size of training noise.
  "dp dp_seed6 assets/checkpoints/dp_cpu_seed6"
  # H2R's decoder trained again under another seed (`--seed 4`), on the same VPM.
  "h2r h2r_seed4 assets/checkpoints/h2r_cpu_seed4"
  # H2R's decoder trained for twice the budget (5000 steps, `--seed 4`), on the same VPM.
  "h2r h2r_long assets/checkpoints/h2r_cpu_long"
  # ... and trained on for 5000 more from its weights (`--init`): 10000 steps in all.
  "h2r h2r_10k assets/checkpoints/h2r_cpu_10k"
  # H2R's decoder trained on twice the data (vk_train_r50, 400 episodes) under h2r_long's recipe.
  "h2r h2r_r50 assets/checkpoints/h2r_cpu_r50"
  # ... and trained on for 5000 more from its weights, as h2r_10k.
  "h2r h2r_r50_10k assets/checkpoints/h2r_cpu_r50_10k"
  # The committed H2R and its 10,000-step decoder scored again after the arm controller's fix
  # (52ad868; README, "Tasks, axes and suites"): the same checkpoints, today's physics.
  "h2r h2r_ctl assets/checkpoints/h2r_cpu"
  "h2r h2r_10k_ctl assets/checkpoints/h2r_cpu_10k"
  # h2r_cpu_10k trained on for 5,000 more steps on the decoder's datasets generated again under
  # the fix (ctl_train_s100, ctl_val; docs/datasets.md): 15,000 steps in all.
  "h2r h2r_15k_ctl assets/checkpoints/h2r_cpu_15k"
  # ... and as `h2r-knn`, through its own index (built from ctl_train_s100).
  "h2r-knn h2r_knn_15k_ctl assets/checkpoints/h2r_cpu_15k"
  # VPP's decoder trained on for 2,500 more steps (`--init`) on ctl_train_s100: 5,000 in all, the
  # budget of h2r_cpu_long.
  "vpp vpp_5k_ctl assets/checkpoints/vpp_cpu_5k"
  # DP and XSkill trained on the same way (2,500 more steps with `--init` on ctl_train_s100).
  "dp dp_5k_ctl assets/checkpoints/dp_cpu_5k"
  "xskill xskill_5k_ctl assets/checkpoints/xskill_cpu_5k"
  # VPP's decoder trained on for 2,500 more (`--init` from vpp_cpu_5k): 7,500 in all.
  "vpp vpp_7k5_ctl assets/checkpoints/vpp_cpu_7k5"
  # The w/o-pretrain decoder trained on the same way (2,500 more with `--init` on ctl_train_s100).
  "h2r-no-pretrain h2r_no_pretrain_5k_ctl assets/checkpoints/h2r_no_pretrain_cpu_5k"
)
dirs=()
# The ceiling, scored under the arm controller's fix (52ad868) like the learned lines after it.
for suite in basic generalization; do
  run "ctl_retarget_$suite" - "$suite" --suite "$suite" --policy retarget --no-render
done
for m in "${methods[@]}"; do
  read -r policy prefix ck <<<"$m"
  if [ ! -f "$ck/config.toml" ]; then
    echo "$policy: no checkpoint at $ck (not run)" >&2
    continue
  fi
  for suite in basic generalization; do
    run "${prefix}_$suite" "$ck" "$suite" --suite "$suite" --policy "$policy" --checkpoint "$ck"
    dirs+=("runs/${prefix}_$suite")
  done
done

out=docs/paper_tables
# The generated files only (README.md, the written account of these runs, stays).
rm -rf "$out"/results-*.json "$out"/report.* "$out"/chart.*
mkdir -p "$out"
scripts/h2r report "${dirs[@]}" runs/ctl_retarget_basic runs/ctl_retarget_generalization --out "$out"
for d in "${dirs[@]}" runs/ctl_retarget_basic runs/ctl_retarget_generalization; do
  cp "$d/results.json" "$out/results-$(basename "$d").json"
done

# The same two tables with each method's longest-trained line in its place (the agreement reads
# each method's first run; every run is one of the above, so nothing is scored again).
longest=(dp_5k_ctl xskill_5k_ctl vpp_7k5_ctl ad_human h2r_no_pretrain_5k_ctl h2r_knn_15k_ctl h2r_15k_ctl)
ldirs=()
for p in "${longest[@]}"; do
  for suite in basic generalization; do
    if [ -f "runs/${p}_$suite/results.json" ]; then ldirs+=("runs/${p}_$suite"); fi
  done
done
rm -rf "$out/longest_trained"
mkdir -p "$out/longest_trained"
scripts/h2r report "${ldirs[@]}" runs/ctl_retarget_basic runs/ctl_retarget_generalization \
  --out "$out/longest_trained"
