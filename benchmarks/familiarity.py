"""Familiarisation benchmark: how fast an estimator stops finding a newly visited room novel.

    python benchmarks/familiarity.py --estimators rnd bigan --seeds 0 1 --json results/familiarity.json
    python benchmarks/familiarity.py --quick                      # a tiny run, about a minute
    python benchmarks/familiarity.py --estimators bigan_before    # the BiGAN's configuration before
    python benchmarks/familiarity.py --update epochs=1            # a quarter of the default schedule

The protocol, per estimator and seed:

1. Warm-up: ``--warm-batches`` batches of 1,024 Montezuma room-1 random-play
   frames (``room_frames(1, ...)``, newest frame), each fitted with the
   recipe's default schedule, ``NoveltyTrainer.update`` (16 steps of 64;
   ``--update`` sets another).
2. ``--mixed-batches`` batches of 1,024 that are 75 % room 1 and 25 % room 0,
   each fitted the same way. Before the first and after each mixed batch,
   room 0's *excess novelty* over room 1 is measured on held-out frames
   (another ``room_frames`` seed, never trained on)::

       excess = (mean B(room 0) - mean B(room 1)) / std B(room 1)

   The headline is the drop of the excess after 4 mixed batches, relative to
   its value before the first (the target is a drop of at least 90 %).

Each update's ``familiarity_drop`` (how much it lowered the novelty of the
states it trained on, in their score std) and its losses are recorded too.
Frames are generated once per seed and cached under ``runs/familiarity_frames``
(gitignored); ``--quick`` uses 3 warm batches of 256 and 4 mixed batches.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from torchrl_adventurer.novelty import NoveltyTrainer, make_estimator
from torchrl_adventurer.validation import room_frames

ROOT = Path(__file__).resolve().parents[1]

SHAPE = (1, 84, 84)
# names accepted by --estimators besides the registered ones: an older
# configuration as (registered name, estimator kwargs, trainer kwargs)
CONFIGS = {
    # the BiGAN before EMA scoring and the slower discriminator (bigan.py's docstring)
    "bigan_before": (
        "bigan",
        {"ema_decay": 0.0, "recon_loss": "l1"},
        {"lr": {"discriminator": 2e-4, "generator": 1e-3}},
    ),
    # EMA scoring and the slow discriminator, but the L1 cycle-consistency loss and E/G at 1e-3
    "bigan_l1": ("bigan", {"recon_loss": "l1"}, {"lr": {"discriminator": 2e-5, "generator": 1e-3}}),
    # today's BiGAN with simultaneous D and E/G steps from one forward pass (NoveltyTrainer's joint_step)
    "bigan_joint": ("bigan", {}, {"joint_step": True}),
    # today's BiGAN, its training steps in bfloat16 under autocast (NoveltyTrainer's compute_dtype)
    "bigan_bf16": ("bigan", {}, {"compute_dtype": torch.bfloat16}),
}
NEW_ROOM_SHARE = 0.25
HELD_OUT = 1024


def frames(seed: int, *, warm: int, mixed: int, batch: int, cache: Path | None) -> dict[str, torch.Tensor]:
    """Room-1 frames for the warm and mixed batches, room-0 frames for the
    mixed batches, and held-out frames of both rooms (a different generator seed)."""
    n_new = int(round(batch * NEW_ROOM_SHARE))
    need = {"room1": warm * batch + mixed * (batch - n_new), "room0": mixed * n_new}
    path = None if cache is None else cache / f"seed{seed}_w{warm}_m{mixed}_b{batch}.pt"
    if path is not None and path.is_file():
        return torch.load(path)
    out = {
        "room1": room_frames(1, need["room1"], seed=seed),
        "room0": room_frames(0, need["room0"], seed=seed),
        "heldout_room1": room_frames(1, HELD_OUT, seed=10_000 + seed),
        "heldout_room0": room_frames(0, HELD_OUT, seed=10_000 + seed),
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(out, path)
    return out


def excess(est, data: dict[str, torch.Tensor]) -> float:
    """Room 0's held-out excess novelty over room 1, in room 1's score std."""
    s1, s0 = est.score(data["heldout_room1"]), est.score(data["heldout_room0"])
    return float((s0.mean() - s1.mean()) / s1.std())


def run(
    name: str,
    data: dict[str, torch.Tensor],
    *,
    seed: int,
    warm: int,
    mixed: int,
    batch: int,
    estimator_kwargs: dict | None = None,
    trainer_kwargs: dict | None = None,
    update_kwargs: dict | None = None,
) -> dict:
    """The protocol for one estimator and seed (see the module docstring).
    ``estimator_kwargs`` / ``trainer_kwargs`` override the defaults (to measure
    an older configuration against the current one); ``update_kwargs`` go to
    every :meth:`NoveltyTrainer.update` (its schedule: ``epochs``,
    ``fraction``, ``minibatches``, ``batch_size``)."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    if name in CONFIGS:
        name, est_kw, tr_kw = CONFIGS[name]
        estimator_kwargs, trainer_kwargs = {**est_kw, **(estimator_kwargs or {})}, {**tr_kw, **(trainer_kwargs or {})}
    est = make_estimator(name, SHAPE, **(estimator_kwargs or {}))
    trainer = NoveltyTrainer(est, **(trainer_kwargs or {}))
    n_new = int(round(batch * NEW_ROOM_SHARE))
    t0 = time.perf_counter()
    schedule = update_kwargs or {}
    warm_logs = [
        trainer.update(data["room1"][i * batch : (i + 1) * batch], generator=gen, **schedule) for i in range(warm)
    ]
    curve, mixed_logs = [excess(est, data)], []
    old = data["room1"][warm * batch :]
    for i in range(mixed):
        obs = torch.cat(
            [old[i * (batch - n_new) : (i + 1) * (batch - n_new)], data["room0"][i * n_new : (i + 1) * n_new]]
        )
        mixed_logs.append(trainer.update(obs[torch.randperm(batch, generator=gen)], generator=gen, **schedule))
        curve.append(excess(est, data))
    at = min(4, mixed)
    return {
        "excess": curve,
        f"drop_at_{at}": 1.0 - curve[at] / curve[0],
        "familiarity_drop_warm": [log["familiarity_drop"] for log in warm_logs],
        "familiarity_drop_mixed": [log["familiarity_drop"] for log in mixed_logs],
        "losses_warm": [{k: v for k, v in log.items() if k.startswith("loss_")} for log in warm_logs],
        "losses_mixed": [{k: v for k, v in log.items() if k.startswith("loss_")} for log in mixed_logs],
        "seconds": time.perf_counter() - t0,
        "steps_per_update": warm_logs[0]["steps"],
    }


UPDATE_KEYS = {"epochs": int, "fraction": float, "minibatches": int, "batch_size": int}


def parse_update(items: list[str]) -> dict:
    """``--update epochs=1 fraction=0.5`` as ``NoveltyTrainer.update`` keywords."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in UPDATE_KEYS:
            raise SystemExit(f"--update takes KEY=VALUE with KEY one of {sorted(UPDATE_KEYS)}, got {item!r}")
        try:
            out[key] = UPDATE_KEYS[key](value)
        except ValueError:
            raise SystemExit(f"--update {key} needs a {UPDATE_KEYS[key].__name__}, got {value!r}") from None
    return out


def summarize(runs: dict[str, dict[str, dict]], at: int) -> dict[str, dict[str, float]]:
    """Per estimator, means over seeds: the drop at ``at`` mixed batches, the
    excess before the first, and the familiarity_drop of the warm and mixed updates."""
    mean = statistics.mean
    return {
        name: {
            f"drop_at_{at}_mean": mean(r[f"drop_at_{at}"] for r in by_seed.values()),
            "excess_before_mean": mean(r["excess"][0] for r in by_seed.values()),
            "familiarity_drop_warm_mean": mean(mean(r["familiarity_drop_warm"]) for r in by_seed.values()),
            "familiarity_drop_mixed_mean": mean(mean(r["familiarity_drop_mixed"]) for r in by_seed.values()),
        }
        for name, by_seed in runs.items()
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--estimators", nargs="+", default=["rnd", "bigan"], help=f"registered names or {', '.join(CONFIGS)}"
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--warm-batches", type=int, default=50)
    p.add_argument("--mixed-batches", type=int, default=8)
    p.add_argument("--batch", type=int, default=1024, help="states per update")
    p.add_argument("--json", default=None, help="write results here")
    p.add_argument(
        "--cache", default=str(ROOT / "runs" / "familiarity_frames"), help="frame cache folder ('' for none)"
    )
    p.add_argument("--quick", action="store_true", help="3 warm batches of 256, 4 mixed: a smoke run")
    p.add_argument(
        "--update",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="the estimators' update schedule (NoveltyTrainer.update: epochs, fraction, minibatches, batch_size); "
        "default: the recipe's, 4 epochs of a fresh 25 %% in 4 minibatches",
    )
    args = p.parse_args(argv)
    schedule = parse_update(args.update)
    if args.quick:
        args.warm_batches, args.mixed_batches, args.batch = 3, 4, 256
    if args.warm_batches < 1 or args.mixed_batches < 1 or args.batch < 4:
        raise SystemExit("--warm-batches and --mixed-batches must be >= 1 and --batch >= 4")
    cache = Path(args.cache) if args.cache else None
    res: dict = {"runs": {name: {} for name in args.estimators}}
    for seed in args.seeds:
        data = frames(seed, warm=args.warm_batches, mixed=args.mixed_batches, batch=args.batch, cache=cache)
        for name in args.estimators:
            r = run(
                name,
                data,
                seed=seed,
                warm=args.warm_batches,
                mixed=args.mixed_batches,
                batch=args.batch,
                update_kwargs=schedule,
            )
            res["runs"][name][str(seed)] = r
            at = min(4, args.mixed_batches)
            curve = " -> ".join(f"{e:.1f}" for e in r["excess"])
            print(
                f"{name} seed {seed}: excess {curve}; drop at {at}: {100 * r[f'drop_at_{at}']:.0f} %; "
                f"familiarity_drop (mixed, mean) {statistics.mean(r['familiarity_drop_mixed']):+.2f}; "
                f"{r['seconds']:.0f} s"
            )
    at = min(4, args.mixed_batches)
    res["summary"] = summarize(res["runs"], at)
    for name, s in res["summary"].items():
        print(
            f"{name}: mean drop at {at}: {100 * s[f'drop_at_{at}_mean']:.0f} %; "
            f"familiarity_drop warm {s['familiarity_drop_warm_mean']:+.2f}, "
            f"mixed {s['familiarity_drop_mixed_mean']:+.2f}"
        )
    res["meta"] = {
        "warm_batches": args.warm_batches,
        "mixed_batches": args.mixed_batches,
        "batch": args.batch,
        "new_room_share": NEW_ROOM_SHARE,
        "held_out": HELD_OUT,
        "seeds": args.seeds,
        "quick": args.quick,
        "update": schedule,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.machine(),
    }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    main()
