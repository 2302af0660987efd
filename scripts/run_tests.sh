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
# the suite on two workers (pytest-xdist, one per core; PYTEST_WORKERS=0 runs it in one process), a test file to a
# worker so that a module's fitted fixtures are built once, each worker on one thread: 570 s against 839 s in one
# process with torch's two threads, on 2 cores beside two grid lanes (docs/testing.md)
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec .venv/bin/python -m pytest -q -n "${PYTEST_WORKERS:-auto}" --dist loadfile --durations=15 "$@"
