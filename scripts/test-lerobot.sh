#!/usr/bin/env bash
# LeRobot end to end, outside the default suite (lerobot 0.4.4 and torch are a ~5 GB install): the
# unmodified `lerobot-eval` evaluates a tiny, locally saved ACT policy on an h2r env, and `h2r eval
# --policy ws://…` runs the same episodes with the same policy; the outcomes must agree.
# Usage: scripts/test-lerobot.sh [EPISODES]   (default 2; the result goes to runs/lerobot_check/summary.json)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bash "$root/scripts/setup-system.sh"
source "$root/scripts/env.sh"
venv="${H2R_LEROBOT_VENV:-$HOME/.cache/h2r-lerobot-venv}"
if [ ! -e "$venv/.h2r-lerobot-1" ]; then
  python3 -m venv "$venv" >&2
  "$venv/bin/python" -m pip install -q --disable-pip-version-check "lerobot==0.4.4" "maturin>=1.9,<2" "websockets>=15,<18" msgpack >&2
  touch "$venv/.h2r-lerobot-1"
fi
export PATH="$venv/bin:$PATH"
cd "$root"
cargo build --release -p h2r-eval >&2
"$venv/bin/python" -m pip install -q --no-build-isolation --disable-pip-version-check "$root/eval/python" >&2
"$venv/bin/python" "$root/eval/python/lerobot_check/compare.py" "$CARGO_TARGET_DIR/release/h2r" "$root/runs/lerobot_check" "${1:-2}"
