#!/usr/bin/env bash
# Makes the Python environment the suite's Python tests use, once: a venv with the unmodified
# openpi-client from PyPI (its WebsocketClientPolicy and msgpack_numpy), websockets, numpy,
# gymnasium, pytest and maturin (which builds the h2r package, eval/python).
# Idempotent and quiet; prints the venv's python. Override the folder with H2R_VENV.
set -euo pipefail
venv="${H2R_VENV:-$HOME/.cache/h2r-venv}"
stamp="$venv/.h2r-requirements-3"
if [ ! -e "$stamp" ]; then
  python3 -m venv "$venv" >&2
  "$venv/bin/python" -m pip install -q --disable-pip-version-check \
    "openpi-client==0.1.2" "websockets>=15,<18" "msgpack>=1.0.5" "numpy>=1.22.4,<2" \
    typing_extensions "gymnasium>=1.0,<2" "pytest>=8" "maturin>=1.9,<2" >&2
  # (typing_extensions: openpi-client imports it without declaring it)
  touch "$stamp"
fi
echo "$venv/bin/python"
