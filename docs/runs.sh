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
