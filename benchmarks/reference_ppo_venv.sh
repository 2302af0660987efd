#!/usr/bin/env bash
# The reference PPO's own venv (.venv-sb3, git-ignored): stable-baselines3 with the same torch, gymnasium-robotics
# and mujoco as the project, none of it imported by the package. Used by benchmarks/reference_ppo.py sb3.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv-sb3/bin/python ] || python3 -m venv .venv-sb3
.venv-sb3/bin/pip install -q "stable-baselines3==2.9.2" "torch==2.13.0" "gymnasium-robotics==1.4.2" "mujoco<3.12"
.venv-sb3/bin/python -c "import stable_baselines3; print('stable-baselines3', stable_baselines3.__version__)"
