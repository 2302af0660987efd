"""What a trained novelty bonus rewards on MultiRoom layouts it never saw, room by room.

    python benchmarks/layout_novelty.py --root runs/grid --tag multiroom_procedural --methods ppo_rnd adventurer \\
        --layouts 20 --json results/exploration/layout_novelty_procedural.json

On procedural layouts every episode is a new layout, so a bonus helps only as
far as what the estimator learnt carries over to layouts it has not seen. This
reads that off each finished run's final estimator (its checkpoint): on each of
``--layouts`` new layouts (layout seeds 30,000 + i; training draws its layouts
from the envs' own generators and ``evaluate`` plays 20,000 + the run's seed),
the view from every free cell the agent can reach, in each of the 4
directions, on the freshly reset layout (doors closed), is scored with the
estimator's raw novelty B(s) and grouped by the room the cell lies in (room 0:
the start room, the last: the goal's). Per room k >= 1::

    excess_k = (mean B(room k) - mean B(room 0)) / std B(room 0)

averaged over layouts: how much more novel the estimator finds a room beyond
the start than the start room, in units of the start room's spread. The
intrinsic reward is standardised (its scale divided out), so this scale-free
contrast is what reaches the advantage; a bonus that leads the agent on, on new
layouts, has ``excess_k > 0``, rising with k. Also recorded: the rank
correlation of room index with B over all views of a layout (Spearman,
averaged over layouts).

Only the final estimators are kept, so this says what the bonus rewards at the
end of training, not while the arms were finding the goal.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

LAYOUT_SEED = 30_000


def layout_views(layout_seed: int, task: str = "multiroom") -> tuple[torch.Tensor, np.ndarray]:
    """The views from every free cell the agent can reach on the reset layout
    ``layout_seed``, each of the 4 directions, and the room of each view."""
    from torchrl_adventurer.envs.minigrid import make_minigrid_gym
    from torchrl_adventurer.maps import minigrid_views

    env = make_minigrid_gym(task, layout_seed=layout_seed)
    env.reset()
    views, where = minigrid_views(env)
    env.close()
    return torch.from_numpy(views), where[:, 2]


@torch.no_grad()
def room_scores(estimator, views: tuple[torch.Tensor, np.ndarray]) -> dict[int, np.ndarray]:
    """``{room: B of the views from that room's cells}``, of one layout's
    :func:`layout_views` (rendered once, scored by every run's estimator)."""
    pixels, rooms = views
    scores = estimator.score(pixels).numpy()
    return {int(k): scores[rooms == k] for k in np.unique(rooms)}


def excess(scores: dict[int, np.ndarray]) -> dict[int, float]:
    """``excess_k`` of every room k >= 1 (see the module docstring)."""
    start = scores[0]
    return {k: float((v.mean() - start.mean()) / max(start.std(), 1e-12)) for k, v in scores.items() if k != 0}


def room_rank_correlation(scores: dict[int, np.ndarray]) -> float:
    from torchrl_adventurer.maps import rank_correlation

    rooms = np.concatenate([np.full(len(v), k) for k, v in scores.items()])
    return rank_correlation(rooms, np.concatenate(list(scores.values())))


def measure(estimator, layouts: list[tuple[torch.Tensor, np.ndarray]]) -> dict:
    """``excess`` per room and the room rank correlation of one estimator, averaged over ``layouts``."""
    per_layout = [room_scores(estimator, v) for v in layouts]
    rooms = sorted({k for s in per_layout for k in s if k != 0})
    ex = [excess(s) for s in per_layout]
    return {
        "excess": {str(k): statistics.fmean(e[k] for e in ex if k in e) for k in rooms},
        "room_rank_correlation": statistics.fmean(room_rank_correlation(s) for s in per_layout),
        "layouts": len(layouts),
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="runs/grid")
    p.add_argument("--tag", default="multiroom_procedural", help="the runs' folder under --root")
    p.add_argument("--methods", nargs="+", default=["ppo_rnd", "adventurer"])
    p.add_argument("--layouts", type=int, default=20)
    p.add_argument(
        "--frames", type=int, default=1_000_000, help="read only the runs whose checkpoint has this many frames"
    )
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.layouts <= 0:
        p.error(f"--layouts must be positive, got {args.layouts}")
    from torchrl_adventurer.plotting import finished_estimators

    res: dict = {"layouts": args.layouts, "layout_seeds": [LAYOUT_SEED, LAYOUT_SEED + args.layouts - 1], "methods": {}}
    layouts = [layout_views(LAYOUT_SEED + i) for i in range(args.layouts)]  # rendered once, scored by every run
    for method in args.methods:
        try:
            done, short = finished_estimators(Path(args.root) / args.tag / method, args.frames)
        except (FileNotFoundError, ValueError) as e:
            p.error(str(e))
        per_seed = {name: {"frames": n, **measure(estimator, layouts)} for name, (n, estimator) in done.items()}
        if short:
            print(f"{method}: left out {', '.join(short)} (fewer than {args.frames:,} frames)")
        if not per_seed:
            continue
        rooms = sorted({k for m in per_seed.values() for k in m["excess"]}, key=int)
        res["methods"][method] = {
            "per_seed": per_seed,
            "mean_excess": {k: statistics.fmean(m["excess"][k] for m in per_seed.values()) for k in rooms},
            "mean_room_rank_correlation": statistics.fmean(m["room_rank_correlation"] for m in per_seed.values()),
        }
        m = res["methods"][method]
        print(
            f"{method}: {len(per_seed)} runs; excess over the start room, rooms {', '.join(rooms)}: "
            f"{', '.join(f'{v:+.2f}' for v in m['mean_excess'].values())}; per seed, the last room: "
            f"{', '.join(format(s['excess'][rooms[-1]], '+.2f') for s in per_seed.values())}; "
            f"room rank correlation {m['mean_room_rank_correlation']:+.2f}"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
