#!/usr/bin/env bash
# Makes the Python environment the suite's protocol tests use, once: a venv with the unmodified
# openpi-client from PyPI (its WebsocketClientPolicy and msgpack_numpy), websockets and numpy.
# Idempotent and quiet; prints the venv's python. Override the folder with H2R_VENV.
set -euo pipefail
venv="${H2R_VENV:-$HOME/.cache/h2r-venv}"
stamp="$venv/.h2r-requirements-2"
if [ ! -e "$stamp" ]; then
  python3 -m venv "$venv" >&2
  "$venv/bin/python" -m pip install -q --disable-pip-version-check \
    "openpi-client==0.1.2" "websockets>=15,<18" "msgpack>=1.0.5" "numpy>=1.22.4,<2" \
    typing_extensions >&2  # openpi-client imports it without declaring it
  touch "$stamp"
fi
echo "$venv/bin/python"
