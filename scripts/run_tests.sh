#!/usr/bin/env bash
# Sets everything up, then lints, builds the docs and runs the test suite (unit tests, doctests, recipe smoke runs).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# lint and layout (configured in pyproject.toml), then the docs: the committed config reference must be current,
# and the site must build without a warning
.venv/bin/ruff check torchrl_adventurer recipes benchmarks tests scripts
.venv/bin/ruff format --check torchrl_adventurer recipes benchmarks tests scripts
.venv/bin/python scripts/gen_config_docs.py --check
bash scripts/build_docs.sh > /dev/null
exec .venv/bin/python -m pytest -q --durations=15 "$@"
