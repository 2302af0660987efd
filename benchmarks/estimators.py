"""Score and train throughput (states/s) of every estimator, in one run.

    python benchmarks/estimators.py --json estimators.json          # full
    python benchmarks/estimators.py --quick --json /tmp/est.json    # under a minute

Inputs: the newest Atari frame (1 x 84 x 84 uint8) and FetchPickAndPlace-sized
vectors (31 floats), batch 256, default estimator settings. ``score`` runs under
``torch.inference_mode``; ``train`` is one ``NoveltyTrainer.step``
(``bigan_joint``: the BiGAN with ``NoveltyTrainer(joint_step=True)``; ``*_bf16``: that
row's training under ``compute_dtype=torch.bfloat16``, scoring in float32). Each rate is
the median of interleaved rounds; ratios are to RND measured in the same run.
Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

from torchrl_adventurer.novelty import NoveltyTrainer, make_estimator
from torchrl_adventurer.novelty.base import cpu_computes_bfloat16

NAMES = [
    "bigan",
    "bigan_joint",
    "bigan_bf16",
    "bigan_joint_bf16",
    "bigan_lg",
    "bigan_ld",
    "rnd",
    "rnd_bf16",
    "vae",
    "gaex",
]
SHAPES = {"image": (1, 84, 84), "vector": (31,)}
#: rows that train a registered estimator with other NoveltyTrainer settings: (estimator, trainer keywords)
VARIANTS = {
    "bigan_joint": ("bigan", {"joint_step": True}),
    "bigan_bf16": ("bigan", {"compute_dtype": torch.bfloat16}),
    "bigan_joint_bf16": ("bigan", {"joint_step": True, "compute_dtype": torch.bfloat16}),
    "rnd_bf16": ("rnd", {"compute_dtype": torch.bfloat16}),
}


def _rate(fn, batch: int, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 2:
        fn()
        n += 1
    return n * batch / (time.perf_counter() - t0)


def _setup(name: str, shape: tuple[int, ...], batch: int):
    torch.manual_seed(0)
    name, trainer_kwargs = VARIANTS.get(name, (name, {}))
    est = make_estimator(name, shape)
    obs = torch.randint(0, 256, (batch, *shape), dtype=torch.uint8) if len(shape) == 3 else torch.randn(batch, *shape)
    trainer = NoveltyTrainer(est, **trainer_kwargs)
    trainer.step(obs)  # normaliser initialised, as in use

    def score():
        with torch.inference_mode():
            est.score(obs)

    def train():
        trainer.step(obs)

    score(), train()  # warm-up
    return {"score_per_s": score, "train_per_s": train}


def measure(
    names: list[str], shape: tuple[int, ...], *, batch: int = 256, seconds: float = 3.0, rounds: int = 5
) -> dict[str, dict[str, float]]:
    """Median over ``rounds`` interleaved rounds (every estimator once per round,
    ``seconds / rounds`` each), so that a slow spell of the machine hits all
    estimators alike and the ratios stay meaningful."""
    fns = {name: _setup(name, shape, batch) for name in names}
    rates: dict[str, dict[str, list[float]]] = {name: {k: [] for k in f} for name, f in fns.items()}
    for _ in range(rounds):
        for name, f in fns.items():
            for key, fn in f.items():
                rates[name][key].append(_rate(fn, batch, seconds / rounds))
    return {name: {k: statistics.median(v) for k, v in r.items()} for name, r in rates.items()}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None, help="write results here")
    p.add_argument("--quick", action="store_true", help="0.5 s per measurement")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the median is reported")
    p.add_argument("--batch", type=int, default=256)
    args = p.parse_args(argv)
    seconds = 0.5 if args.quick else 3.0
    res: dict = {kind: {} for kind in SHAPES}
    for kind, shape in SHAPES.items():
        res[kind] = measure(NAMES, shape, batch=args.batch, seconds=seconds, rounds=args.rounds)
        ref = res[kind]["rnd"]
        for name in NAMES:
            r = res[kind][name]
            r["score_vs_rnd"] = r["score_per_s"] / ref["score_per_s"]
            r["train_vs_rnd"] = r["train_per_s"] / ref["train_per_s"]
    res["meta"] = {
        "batch": args.batch,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),  # AVX2, AVX512, ...
        "cpu_computes_bfloat16": cpu_computes_bfloat16(),  # else the *_bf16 rows are emulated
        "machine": platform.machine(),
        "quick": args.quick,
        "rounds": args.rounds,
        "seconds_per_measurement": seconds,
    }
    lines = ["| input | estimator | score states/s | x RND | train states/s | x RND |", "|---|---|---|---|---|---|"]
    for kind in SHAPES:
        for name in NAMES:
            r = res[kind][name]
            lines.append(
                f"| {kind} | {name} | {r['score_per_s']:,.0f} | {r['score_vs_rnd']:.2f} | "
                f"{r['train_per_s']:,.0f} | {r['train_vs_rnd']:.2f} |"
            )
    print("\n".join(lines))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    main()
