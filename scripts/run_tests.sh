#!/usr/bin/env bash
# Sets everything up, then runs the test suite (unit tests, doctests, recipe smoke runs).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -q --durations=15 "$@"
