# Sourced by the scripts: a fixed build folder outside the clone (shared between clones and CI) and
# the runtime folder Mesa expects.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/h2r-target}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/h2r-xdg-$(id -u)}"
