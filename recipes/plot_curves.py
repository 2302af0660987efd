"""Learning curves (mean and std band over seeds) of one or several run folders.

    python recipes/plot_curves.py runs/mz_bigan_s0 runs/mz_bigan_s1 runs/mz_none_s0 --out curves.png

Runs sharing env and novelty estimator (their config.json) are one curve.
"""

from __future__ import annotations

import argparse

from torchrl_adventurer.plotting import plot_runs


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run folders (output_dir of ppo_adventurer.py)")
    p.add_argument("--out", default="curves.png", help="PNG path")
    p.add_argument("--metrics", nargs="+", default=["train/episode_return"], help="metric names, e.g. train/rooms_visited")
    args = p.parse_args(argv)
    print(plot_runs(args.runs, args.out, metrics=tuple(args.metrics)))


if __name__ == "__main__":
    main()
