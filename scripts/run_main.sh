#!/usr/bin/env bash
# Sets everything up, then runs the main job: PPO + Adventurer (BiGAN novelty) on
# Montezuma's Revenge, 49,152 frames (~8-10 min on 2 CPU cores). Extra key=value
# arguments override the defaults, e.g. `bash scripts/run_main.sh env=fetch_pick_and_place`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python recipes/ppo_adventurer.py env=montezuma novelty=bigan total_frames=49152 num_envs=8 output_dir=runs/main "$@"
