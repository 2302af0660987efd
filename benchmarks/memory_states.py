"""Where the object is in the states a resettable run's memory holds at the end of training.

    python benchmarks/memory_states.py --env hand_manipulate_block --root runs/grid_robotics \\
        --methods adventurer_reset --json results/exploration/memory_states_hand_manipulate_block.json

With the resettable premise every episode may start from one of the K most novel states of the
previous batch (:class:`torchrl_adventurer.envs.memory.NoveltyMemory`), so what those states hold
decides what the policy can still do. A finished run's checkpoint keeps both memories (the one its
episodes are restored from and the one being filled); this restores each of their states into a
fresh env of the task (:func:`torchrl_adventurer.envs.snapshot.restore`, the premise's own path) and
reads the object's position from the observation's achieved goal. Beside it, ``--starts`` starts
of the env itself (env seeds ``SEED`` + i): a state whose object lies more than ``--drop`` metres
below the lowest start has the object fallen (off Fetch's table; out of the Shadow hand's palm).
Per run: how many states, their object heights (min / median / max), how many are fallen, and
the distance of each state's object from the nearest start position (median / max).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

SEED = 50_000


def memory_of(checkpoint: str | Path) -> tuple[int, list[tuple[float, dict]]]:
    """A run's frames and its memories' ``(novelty, env state)`` pairs, the restored-from memory
    first. Raises ``ValueError`` for a run without the resettable premise."""
    from torchrl_adventurer.envs.snapshot import decode_state

    ckpt = torch.load(checkpoint, weights_only=True)
    mem = ckpt["parts"].get("memory")
    if mem is None:
        raise ValueError(f"{checkpoint} has no novelty memory: the run did not use the resettable premise")
    pairs = [(float(b), decode_state(s)) for b, s in list(mem["previous"]) + list(mem["current"])]
    return int(ckpt["counters"]["frames"]), pairs


def _object_position(env, flat_obs: np.ndarray) -> np.ndarray:
    """The object's position: the first three entries of the achieved goal, which ends the flat
    observation (as in ``benchmarks/object_novelty.py``)."""
    goal_dim = int(np.prod(env.unwrapped.observation_space["achieved_goal"].shape))
    return np.asarray(flat_obs, np.float64)[-goal_dim:][:3]


def object_positions(env_name: str, states: list[dict]) -> np.ndarray:
    """The object's position (metres, world frame) in each of ``states``, restored into one env."""
    from torchrl_adventurer.envs.robotics import make_robotics_gym
    from torchrl_adventurer.envs.snapshot import restore

    env = make_robotics_gym(env_name, seed=SEED)
    out = [_object_position(env, restore(env, state)) for state in states]
    env.close()
    return np.stack(out) if out else np.zeros((0, 3))


def start_positions(env_name: str, starts: int, seed: int = SEED) -> np.ndarray:
    """The object's position at ``starts`` resets of the env, from env seeds ``seed`` + i."""
    from torchrl_adventurer.envs.robotics import make_robotics_gym

    env = make_robotics_gym(env_name)
    out = [_object_position(env, env.reset(seed=seed + i)[0]) for i in range(starts)]
    env.close()
    return np.stack(out)


def summarise(positions: np.ndarray, starts: np.ndarray, drop: float) -> dict:
    """Heights, the fallen count (more than ``drop`` below the lowest start) and the distance to
    the nearest start of the memory's object positions."""
    if not len(positions):
        raise ValueError("the memory holds no state")
    z, floor = positions[:, 2], float(starts[:, 2].min())
    nearest = np.linalg.norm(positions[:, None, :] - starts[None, :, :], axis=-1).min(axis=1)
    return {
        "states": int(len(positions)),
        "height": {"min": float(z.min()), "median": float(np.median(z)), "max": float(z.max())},
        "fallen": int((z < floor - drop).sum()),
        "distance_to_nearest_start": {"median": float(np.median(nearest)), "max": float(nearest.max())},
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="hand_manipulate_block", choices=["fetch_pick_and_place", "hand_manipulate_block"])
    p.add_argument("--root", default="runs/grid_robotics", help="the lanes' root: the runs' checkpoints are there")
    p.add_argument("--methods", nargs="+", default=["adventurer_reset"])
    p.add_argument("--starts", type=int, default=64, help="env starts that set the object's start positions")
    p.add_argument("--drop", type=float, default=0.05, help="metres below the lowest start that count as fallen")
    p.add_argument(
        "--frames", type=int, default=1_000_000, help="read only the runs whose checkpoint has this many frames"
    )
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.starts <= 0:
        p.error(f"--starts must be positive, got {args.starts}")
    if args.drop < 0:
        p.error(f"--drop must be at least 0, got {args.drop}")
    starts = start_positions(args.env, args.starts)
    z0 = starts[:, 2]
    res: dict = {
        "env": args.env,
        "starts": args.starts,
        "env_seeds": [SEED, SEED + args.starts - 1],
        "start_height": {"min": float(z0.min()), "median": float(np.median(z0)), "max": float(z0.max())},
        "drop": args.drop,
        "methods": {},
    }
    print(f"{args.env}: the object starts at heights {z0.min():.3f}-{z0.max():.3f} m ({args.starts} starts)")
    for method in args.methods:
        runs = sorted(r for r in (Path(args.root) / args.env / method).glob("seed*") if (r / "checkpoint.pt").is_file())
        if not runs:
            p.error(f"no run with a checkpoint under {Path(args.root) / args.env / method}")
        per_seed = {}
        for run in runs:
            try:
                frames, pairs = memory_of(run / "checkpoint.pt")
            except ValueError as e:
                p.error(str(e))
            if frames < args.frames:
                print(f"{method}/{run.name}: left out ({frames:,} frames, fewer than {args.frames:,})")
                continue
            s = summarise(object_positions(args.env, [st for _, st in pairs]), starts, args.drop)
            per_seed[run.name] = {"frames": frames, **s}
            h = s["height"]
            print(
                f"{method}/{run.name}: {s['states']} memory states, object heights {h['min']:.3f} / "
                f"{h['median']:.3f} / {h['max']:.3f} m (min / median / max), {s['fallen']} fallen; "
                f"median distance to the nearest start {s['distance_to_nearest_start']['median']:.3f} m"
            )
        res["methods"][method] = {"per_seed": per_seed}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
