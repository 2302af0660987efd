"""Collection + update SPS of PPO, PPO + RND and PPO + Adventurer on Montezuma
(or another task, ``--env``), the env-only bound (random policy, same
vectorisation), scaling with num_envs, and peak memory. Every configuration
runs in its own process.

    python benchmarks/pipeline.py --json pipeline.json          # full: 16 envs x 128 steps, 4 epochs x 4 minibatches
    python benchmarks/pipeline.py --quick --json /tmp/pipe.json # under a minute or two
    python benchmarks/pipeline.py --env multiroom --batches 8 --no-scaling --json results/pipeline_minigrid.json
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _collector_sps(env, num_envs: int, batches: int, steps: int) -> dict:
    """Random-policy collector SPS over ``batches`` batches, after a warm-up batch."""
    from torchrl.collectors import Collector

    collector = Collector(env, None, frames_per_batch=num_envs * steps, total_frames=num_envs * steps * (batches + 1))
    it = iter(collector)
    next(it)  # warm-up batch
    t0, frames = time.perf_counter(), 0
    for batch in it:
        frames += batch.numel()
    collector.shutdown()
    return {"sps": frames / (time.perf_counter() - t0)}


def _env_only(num_envs: int, batches: int, steps: int, env: str = "montezuma") -> dict:
    from torchrl_adventurer.envs.factory import make_env

    return _collector_sps(make_env(env, num_envs=num_envs, vector=True), num_envs, batches, steps)  # the recipe's envs


def _env_only_ale_vector(num_envs: int, batches: int, steps: int) -> dict:
    """The reference bound: ale-py's C++ ``AtariVectorEnv`` (no RAM cells, no
    state clone, so the recipe does not use it) through TorchRL's ``GymWrapper``."""
    from ale_py.vector_env import AtariVectorEnv
    from torchrl.envs import GymWrapper

    env = GymWrapper(AtariVectorEnv("montezuma_revenge", num_envs, autoreset_mode="SameStep", repeat_action_probability=0.25), categorical_action_encoding=True)
    return _collector_sps(env, num_envs, batches, steps)


def _recipe(novelty: str, num_envs: int, batches: int, steps: int, env: str = "montezuma") -> dict:
    from torchrl_adventurer import load_recipe

    ppo_adventurer = load_recipe("ppo_adventurer")

    with tempfile.TemporaryDirectory() as out:
        ppo_adventurer.main([f"novelty={novelty}", f"env={env}", f"num_envs={num_envs}", f"rollout_steps={steps}", f"total_frames={num_envs * steps * batches}",
                             f"output_dir={out}", "progress=false", "eval_every=0", "checkpoint_every=1000", "obs_norm_warmup=128"])  # the warm-up is outside time/sps
        rows = (Path(out) / "csv" / "scalars" / "time" / "sps.csv").read_text().splitlines()
    return {"sps": float(rows[-1].split(",")[1])}


def _child(spec: dict) -> None:
    import torch

    torch.manual_seed(0)
    fn = {"env_only": _env_only, "env_only_ale_vector": _env_only_ale_vector, "recipe": _recipe}[spec["kind"]]
    args = {k: v for k, v in spec.items() if k != "kind"}
    res = fn(**args)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("RESULT " + json.dumps(res))


def run(spec: dict) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True, cwd=ROOT)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return {**spec, **json.loads(line[7:])}
    raise RuntimeError(f"benchmark child {spec} failed:\n{proc.stderr[-3000:]}")


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--env", default="montezuma", help="the task (the AtariVectorEnv bound is measured for montezuma only)")
    p.add_argument("--batches", type=int, default=None, help="batches a configuration (default 4, --quick 2)")
    p.add_argument("--no-scaling", action="store_true", help="skip the num_envs scaling rows")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        _child(json.loads(args.child))
        return {}
    steps, batches = (32, 2) if args.quick else (128, 4)
    batches = args.batches or batches
    envs = 4 if args.quick else 16
    atari = args.env == "montezuma"
    res: dict = {"settings": {"env": args.env, "rollout_steps": steps, "batches": batches, "num_envs": envs, "ppo": "4 epochs x 4 minibatches"}}
    res["env_only"] = run({"kind": "env_only", "num_envs": envs, "batches": batches, "steps": steps, "env": args.env})
    # the C++ vector env bound exists for Atari only; elsewhere our env-only rate stands in
    res["env_only_ale_vector"] = run({"kind": "env_only_ale_vector", "num_envs": envs, "batches": batches, "steps": steps}) if atari else res["env_only"]
    res["methods"] = {name: run({"kind": "recipe", "novelty": nov, "num_envs": envs, "batches": batches, "steps": steps, "env": args.env}) for name, nov in (("ppo", "none"), ("ppo_rnd", "rnd"), ("ppo_adventurer", "bigan"))}
    for r in res["methods"].values():
        r["fraction_of_env_only"] = r["sps"] / res["env_only"]["sps"]
        r["fraction_of_ale_vector_env_only"] = r["sps"] / res["env_only_ale_vector"]["sps"]
    res["methods"]["ppo_adventurer"]["vs_ppo_rnd"] = res["methods"]["ppo_adventurer"]["sps"] / res["methods"]["ppo_rnd"]["sps"]
    scale = [] if args.no_scaling or not atari else [1, 2] if args.quick else [1, 2, 4, 8, 16]
    res["scaling"] = {
        "env_only": {n: run({"kind": "env_only", "num_envs": n, "batches": batches, "steps": steps})["sps"] for n in scale},
        "ppo_adventurer": {n: run({"kind": "recipe", "novelty": "bigan", "num_envs": n, "batches": batches, "steps": steps})["sps"] for n in scale},
    }
    ale = res["env_only_ale_vector"]
    lines = ["| method | SPS | fraction of env-only | fraction of AtariVectorEnv env-only | peak RSS MB |", "|---|---|---|---|---|",
             f"| env only (random policy, our vector env) | {res['env_only']['sps']:.0f} | 1.00 | {res['env_only']['sps'] / ale['sps']:.2f} | {res['env_only']['peak_rss_mb']:.0f} |",
             *([f"| env only (random policy, ale-py AtariVectorEnv) | {ale['sps']:.0f} | | 1.00 | {ale['peak_rss_mb']:.0f} |"] if atari else [])]
    for name, r in res["methods"].items():
        lines.append(f"| {name} | {r['sps']:.0f} | {r['fraction_of_env_only']:.2f} | {r['fraction_of_ale_vector_env_only']:.2f} | {r['peak_rss_mb']:.0f} |")
    lines.append(f"\nPPO + Adventurer / PPO + RND: {res['methods']['ppo_adventurer']['vs_ppo_rnd']:.2f}")
    if scale:
        lines += ["", "| num_envs | " + " | ".join(map(str, scale)) + " |", "|---|" + "---|" * len(scale)]
        for name, row in res["scaling"].items():
            lines.append(f"| {name} | " + " | ".join(f"{row[n]:.0f}" for n in scale) + " |")
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
