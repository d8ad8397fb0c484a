# Sourced by docs/make_*.sh: `run NAME CHECKPOINT|- SUITE EVAL_FLAGS...` scores one run into
# runs/NAME with 2 workers, resuming an interrupted one and keeping a finished one. A run whose
# results are committed under $kept_dir (results-NAME.json, or in a folder one or two levels
# below) is reused instead while its checkpoint and episode set are still the ones it was scored with
# (docs/committed_results.py checks the hashes; SUITE `@runs/RUN` for a sampled set, whose hash
# that finished run holds), so a fresh machine does not score again what the repository already holds.
run() {
  local name=$1 ck=$2 suite=$3
  shift 3
  if [ -f "runs/$name/results.json" ]; then return; fi
  local kept
  kept=$(ls "$kept_dir/results-$name.json" "$kept_dir"/*/"results-$name.json" \
    "$kept_dir"/*/*/"results-$name.json" 2>/dev/null | head -n 1 || true)
  if [ ! -f "runs/$name/run.json" ] && python3 docs/committed_results.py "$kept" "$ck" "$suite"; then
    mkdir -p "runs/$name"
    cp "$kept" "runs/$name/results.json"
    echo "$name: reusing $kept (same checkpoint and episodes)"
    return
  fi
  local resume=()
  if [ -f "runs/$name/run.json" ]; then resume=(--resume); fi
  scripts/h2r eval "$@" --workers 2 --out "runs/$name" "${resume[@]}"
}

# `report DEST RUN...`: `h2r report` over runs/RUN... into DEST, and a copy of each run's
# results.json as DEST/results-RUN.json (what `run` reuses), except for the runs already kept under
# $kept_elsewhere (when set: another script's folder that keeps them).
report() {
  local dest=$1
  shift
  local dirs=()
  for n in "$@"; do dirs+=("runs/$n"); done
  scripts/h2r report "${dirs[@]}" --out "$dest"
  for n in "$@"; do
    if [ -n "${kept_elsewhere:-}" ] && [ -f "$kept_elsewhere/results-$n.json" ]; then continue; fi
    cp "runs/$n/results.json" "$dest/results-$n.json"
  done
}

# `checkpoint_runs REF H2R KNN CK`: the runs of one Human2Robot checkpoint's full report. On every
# suite's committed set: the privileged reference (REF_SUITE, the ceiling), CK as `h2r` (H2R_SUITE)
# and as `h2r-knn` (KNN_SUITE); the same three on the held-out seed 300 (..._basic_s300); and the
# human-video controls: the designated-object suite with the episode's own and the next episode's
# video (REF_controls, H2R_controls, H2R_controls_nextep), the first 5 episodes of every basic row
# shown another task's video (H2R_basic_othertask5; the reference on the same 35, seconds,
# REF_basic_first5, is the witness of their episode set for reusing the run) and the long-horizon
# tasks shown the next episode's video (H2R_long_horizon_nextep).
checkpoint_runs() {
  local ref=$1 h2r=$2 knn=$3 ck=$4 suite
  for suite in basic generalization long_horizon writing; do
    run "${ref}_$suite" - "$suite" --suite "$suite" --policy retarget --no-render
    run "${h2r}_$suite" "$ck" "$suite" --suite "$suite" --policy h2r --checkpoint "$ck"
    run "${knn}_$suite" "$ck" "$suite" --suite "$suite" --policy h2r-knn --checkpoint "$ck"
  done
  local s300=(--suite basic --seed 300)
  run "${ref}_basic_s300" - basic_s300 "${s300[@]}" --policy retarget --no-render
  run "${h2r}_basic_s300" "$ck" "@runs/${ref}_basic_s300" "${s300[@]}" --policy h2r --checkpoint "$ck"
  run "${knn}_basic_s300" "$ck" "@runs/${ref}_basic_s300" "${s300[@]}" --policy h2r-knn --checkpoint "$ck"
  run "${ref}_controls" - controls --suite controls --policy retarget --no-render
  run "${h2r}_controls" "$ck" controls --suite controls --policy h2r --checkpoint "$ck"
  run "${h2r}_controls_nextep" "$ck" controls --suite controls --policy h2r --checkpoint "$ck" \
    --human-video next-episode
  run "${ref}_basic_first5" - basic_first5 --suite basic --episodes 5 --policy retarget --no-render
  run "${h2r}_basic_othertask5" "$ck" "@runs/${ref}_basic_first5" --suite basic --episodes 5 \
    --policy h2r --checkpoint "$ck" --human-video other-task
  run "${h2r}_long_horizon_nextep" "$ck" long_horizon --suite long_horizon --policy h2r \
    --checkpoint "$ck" --human-video next-episode
}

# `checkpoint_reports OUT REF H2R KNN`: the reports of checkpoint_runs' runs: every suite into OUT,
# the held-out seed into OUT/heldout_s300, the controls into OUT/controls (their generated files
# replaced; OUT/README.md, the written account, stays).
checkpoint_reports() {
  local out=$1 ref=$2 h2r=$3 knn=$4 suite
  rm -rf "$out/heldout_s300" "$out/controls" "$out"/results-*.json "$out"/report.* "$out"/chart.*
  mkdir -p "$out/heldout_s300" "$out/controls"
  local all=()
  for suite in basic generalization long_horizon writing; do
    all+=("${h2r}_$suite" "${knn}_$suite" "${ref}_$suite")
  done
  report "$out" "${all[@]}"
  report "$out/heldout_s300" "${h2r}_basic_s300" "${knn}_basic_s300" "${ref}_basic_s300"
  report "$out/controls" "${h2r}_basic" "${h2r}_basic_othertask5" "${h2r}_long_horizon" \
    "${h2r}_long_horizon_nextep" "${h2r}_controls" "${h2r}_controls_nextep" "${ref}_controls"
}
