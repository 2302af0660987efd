#!/usr/bin/env bash
# Creates .venv (if missing) and installs torchrl-adventurer with its test extras.
# torch is pinned to 2.13.0, the CPU wheel kept on this machine's disk, when the
# venv has no torch yet: a bare "torch" requirement would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
    .venv/bin/pip install -q "torch==2.13.0"
fi
.venv/bin/pip install -q -e ".[test]"
