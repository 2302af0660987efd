"""What a trained novelty bonus rewards on the robotics tasks: the states where the object has left its
start against those where it has not.

    python benchmarks/object_novelty.py --env fetch_pick_and_place --root runs/grid_robotics \\
        --methods ppo_rnd adventurer --episodes 256 --json results/exploration/object_novelty_fetch_pick_and_place.json

On FetchPickAndPlace a sparse reward's chance successes come from episodes whose goal lies where the
object starts, so plain PPO learns to keep away from the object; a bonus can take it back only if
its estimator finds the states where the object has moved more novel than those where it has not.
This reads that off each finished run's final estimator (its checkpoint). ``--episodes`` episodes
of uniform-random actions (env seeds ``SEED`` + i, none of them a seed the grid trains or evaluates
on) are played once, and each state is scored with the estimator's raw novelty B(s). A state is
*moved* when the object is more than 2 cm from where its episode started it
(:data:`torchrl_adventurer.metrics.OBJECT_MOVED`); on HandManipulateBlock, whose fingers push the
block that far in every episode, when the block has turned from its start past ``--threshold``
radians: a quarter turn (:data:`torchrl_adventurer.metrics.OBJECT_TURNED`, the grid's test) by
default, which random play's states pass too rarely to measure (none of 25,600 states of 256
episodes), so the Hand's probe takes an eighth, ``--threshold 0.785``. Per run:

- ``auc``: the probability that a moved state scores above an unmoved one (ties count a half;
  0.5: the bonus does not tell them apart, 1: every moved state is more novel);
- ``excess``: ``(mean B(moved) - mean B(unmoved)) / std B(unmoved)``, as in
  ``benchmarks/layout_novelty.py``;
- ``rank_correlation``: Spearman's, of B with the object's distance from its start (Hand: its
  turn angle) over every state.

Random play is the probe, not the policy's own states: the same states for every run, with the
object moved often enough (about a tenth of Fetch's episodes) to measure. Only final estimators are
kept, so this says what each bonus rewards at the end of training.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch

SEED = 40_000


def probe_states(env_name: str, episodes: int, seed: int = SEED, threshold: float | None = None) -> dict:
    """``episodes`` episodes of uniform-random actions on ``env_name``, episode i from env seed
    ``seed + i``: every state's observation (as the grid's envs give it), how far the object is
    from its start (Fetch: metres; Hand: the block's turn, radians) and whether that is past
    ``threshold`` (by default the grid's: 2 cm on Fetch, a quarter turn on Hand)."""
    from torchrl_adventurer.envs.robotics import make_robotics_gym, rotation_angle
    from torchrl_adventurer.metrics import OBJECT_MOVED, OBJECT_TURNED

    env = make_robotics_gym(env_name)
    goal_dim = int(np.prod(env.unwrapped.observation_space["achieved_goal"].shape))
    obs_list, away = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        env.action_space.seed(seed + i)
        start = obs[-goal_dim:].copy()  # the achieved goal: the object's position (Hand: and orientation)
        done = False
        while not done:
            obs_list.append(obs)
            achieved = obs[-goal_dim:]
            if env.fetch:
                away.append(float(np.linalg.norm(achieved[:3] - start[:3])))
            else:
                away.append(rotation_angle(achieved[3:7].astype(np.float64), start[3:7].astype(np.float64)))
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    level = threshold if threshold is not None else OBJECT_MOVED if env.fetch else float(OBJECT_TURNED)
    env.close()
    away_arr = np.asarray(away)
    return {
        "observation": np.stack(obs_list).astype(np.float32),
        "away": away_arr,
        "moved": away_arr > level,
        "threshold": level,
    }


def auc(moved: np.ndarray, unmoved: np.ndarray) -> float:
    """P(a moved state's score > an unmoved one's), ties a half (the Mann-Whitney U over the pairs)."""
    if not len(moved) or not len(unmoved):
        raise ValueError(f"auc needs states of both kinds, got {len(moved)} moved and {len(unmoved)} unmoved")
    ordered = np.sort(unmoved)
    below = np.searchsorted(ordered, moved, side="left")  # unmoved scores under each moved one
    tied = np.searchsorted(ordered, moved, side="right") - below
    return float((below + 0.5 * tied).sum() / (len(moved) * len(unmoved)))


def measure(scores: np.ndarray, probe: dict[str, np.ndarray]) -> dict:
    """``auc``, ``excess`` and ``rank_correlation`` of one estimator's scores of the probe's states."""
    from torchrl_adventurer.maps import rank_correlation

    moved, unmoved = scores[probe["moved"]], scores[~probe["moved"]]
    return {
        "auc": auc(moved, unmoved),
        "excess": float((moved.mean() - unmoved.mean()) / max(unmoved.std(), 1e-12)),
        "rank_correlation": rank_correlation(probe["away"], scores),
    }


@torch.no_grad()
def score_states(estimator, observations: np.ndarray, batch: int = 4096) -> np.ndarray:
    x = torch.from_numpy(observations)
    return torch.cat([estimator.score(x[i : i + batch]) for i in range(0, len(x), batch)]).numpy()


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="fetch_pick_and_place", choices=["fetch_pick_and_place", "hand_manipulate_block"])
    p.add_argument("--root", default="runs/grid_robotics", help="the lanes' root: the runs' checkpoints are there")
    p.add_argument("--methods", nargs="+", default=["ppo_rnd", "adventurer"])
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="how far from its start a state's object counts as moved (Fetch: metres, default 0.02; "
        "Hand: radians of turn, default a quarter turn)",
    )
    p.add_argument(
        "--frames", type=int, default=1_000_000, help="read only the runs whose checkpoint has this many frames"
    )
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.episodes <= 0:
        p.error(f"--episodes must be positive, got {args.episodes}")
    from torchrl_adventurer.plotting import finished_estimators

    if args.threshold is not None and args.threshold <= 0:
        p.error(f"--threshold must be positive, got {args.threshold}")
    probe = probe_states(args.env, args.episodes, threshold=args.threshold)
    if not probe["moved"].any() or probe["moved"].all():
        kind = "moved" if not probe["moved"].any() else "unmoved"
        p.error(
            f"{args.episodes} episodes of random play gave no {kind} state: play more episodes or move "
            "--threshold (on Hand random play rarely turns the block a quarter turn: --threshold 0.785, an eighth)"
        )
    res: dict = {
        "env": args.env,
        "episodes": args.episodes,
        "env_seeds": [SEED, SEED + args.episodes - 1],
        "states": int(len(probe["moved"])),
        "threshold": probe["threshold"],
        "moved_states": int(probe["moved"].sum()),
        "methods": {},
    }
    print(f"{args.env}: {res['states']} states of random play, {res['moved_states']} of them moved")
    for method in args.methods:
        try:
            done, short = finished_estimators(Path(args.root) / args.env / method, args.frames)
        except (FileNotFoundError, ValueError) as e:
            p.error(str(e))
        per_seed = {
            name: {"frames": n, **measure(score_states(estimator, probe["observation"]), probe)}
            for name, (n, estimator) in done.items()
        }
        if short:
            print(f"{method}: left out {', '.join(short)} (fewer than {args.frames:,} frames)")
        if not per_seed:
            continue
        mean = {k: statistics.fmean(s[k] for s in per_seed.values()) for k in ("auc", "excess", "rank_correlation")}
        res["methods"][method] = {"per_seed": per_seed, "mean": mean}
        print(
            f"{method}: {len(per_seed)} runs; moved above unmoved (AUC) {mean['auc']:.3f}, excess "
            f"{mean['excess']:+.2f}, rank correlation with the distance from the start "
            f"{mean['rank_correlation']:+.2f}; AUC per seed "
            f"{', '.join(format(s['auc'], '.3f') for s in per_seed.values())}"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
