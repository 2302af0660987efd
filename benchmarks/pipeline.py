"""Collection + update SPS of PPO, PPO + RND and PPO + Adventurer on Montezuma
(or another task, ``--env``), the env-only bound (random policy, same
vectorisation), scaling with num_envs, and peak memory. Every configuration
runs in its own process.

    python benchmarks/pipeline.py --json pipeline.json          # full: 16 envs x 128 steps, 4 epochs x 4 minibatches
    python benchmarks/pipeline.py --quick --json /tmp/pipe.json # under a minute or two
    python benchmarks/pipeline.py --env multiroom --batches 8 --no-scaling --json results/pipeline_minigrid.json
    python benchmarks/pipeline.py --collectors --env multiroom --json results/collectors.json  \
# single, multi (fork, spawn), async, ray (1, 2)
    python benchmarks/pipeline.py --profile --env multiroom --batches 6 --json results/profile_multiroom.json  \
# seconds per phase of a batch, per arm
    python benchmarks/pipeline.py --env multiroom --device cuda --json pipeline_cuda.json  # learner on a GPU
    python benchmarks/pipeline.py --env multiroom --set collector=async novelty_joint_step=true  # any recipe keys

``--device`` and ``--set`` apply to every recipe run (not to the env-only rows).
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

    env = GymWrapper(
        AtariVectorEnv("montezuma_revenge", num_envs, autoreset_mode="SameStep", repeat_action_probability=0.25),
        categorical_action_encoding=True,
    )
    return _collector_sps(env, num_envs, batches, steps)


def _recipe(
    novelty: str,
    num_envs: int,
    batches: int,
    steps: int,
    env: str = "montezuma",
    collector: list[str] = (),
    extra: list[str] = (),
) -> dict:
    """The recipe's ``time/sps`` after its last batch; its SPS over the batches
    but the first (``steady_sps``; the first waits for worker processes or Ray
    actors to start); the learner's mean update time per batch
    (``time/update_s``) over the same batches."""
    from torchrl_adventurer.trainers import adventurer as trainer_module

    ppo_adventurer = trainer_module

    with tempfile.TemporaryDirectory() as out:
        ppo_adventurer.main(
            [
                f"novelty={novelty}",
                f"env={env}",
                f"num_envs={num_envs}",
                f"rollout_steps={steps}",
                f"total_frames={num_envs * steps * batches}",
                f"output_dir={out}",
                "progress=false",
                "eval_every=0",
                "checkpoint_every=1000",
                "obs_norm_warmup=128",  # the warm-up is outside time/sps
                *collector,
                *extra,
            ]
        )
        scalars = Path(out) / "csv" / "scalars" / "time"
        rows = [tuple(map(float, r.split(",")[:2])) for r in (scalars / "sps.csv").read_text().splitlines()]
        updates = [float(r.split(",")[1]) for r in (scalars / "update_s.csv").read_text().splitlines()[1:]]
    (f1, s1), (fn, sn) = rows[0], rows[-1]  # time/sps is cumulative: frames / seconds since the loop started
    steady = (fn - f1) / (fn / sn - f1 / s1)  # without the first batch, which waits for the workers to start
    return {"sps": sn, "steady_sps": steady, "update_s": sum(updates) / len(updates)}


#: the arms of ``--profile`` (recipe overrides)
PROFILE_ARMS = {
    "ppo": ["novelty=none"],
    "ppo_rnd": ["novelty=rnd"],
    "ppo_adventurer": ["novelty=bigan"],
    "adventurer_episodic": ["novelty=bigan", "episodic=product"],
}


def _phases(overrides: list[str], num_envs: int, batches: int, steps: int, env: str, extra: list[str] = ()) -> dict:
    """The recipe's seconds per phase of a batch (``time/<phase>_s``, trainers.timing.PHASES),
    averaged over the batches but the first (which waits for the first collection's warm start),
    and the batch's wall time (the sum of the phases plus what no phase covers: logging)."""
    from torchrl_adventurer.trainers import adventurer as trainer_module
    from torchrl_adventurer.trainers.timing import PHASES

    with tempfile.TemporaryDirectory() as out:
        trainer_module.main(
            [
                f"env={env}",
                f"num_envs={num_envs}",
                f"rollout_steps={steps}",
                f"total_frames={num_envs * steps * (batches + 1)}",
                f"output_dir={out}",
                "progress=false",
                "eval_every=0",
                "checkpoint_every=1000",
                "obs_norm_warmup=128",
                *overrides,
                *extra,
            ]
        )
        scalars = Path(out) / "csv" / "scalars" / "time"

        def mean(name: str) -> float | None:
            f = scalars / f"{name}.csv"
            if not f.is_file():
                return None
            values = [float(r.split(",")[1]) for r in f.read_text().splitlines()[1:]]
            return sum(values) / len(values)

        phases = {name: s for name in PHASES if (s := mean(f"{name}_s")) is not None}
        sps = [tuple(map(float, r.split(",")[:2])) for r in (scalars / "sps.csv").read_text().splitlines()]
    (f1, s1), (fn, sn) = sps[0], sps[-1]
    batch_s = (fn / sn - f1 / s1) / (len(sps) - 1)  # wall time per batch, the first left out
    return {"phases": phases, "batch_s": batch_s, "steady_sps": num_envs * steps / batch_s}


def _profile_table(res: dict) -> str:
    from torchrl_adventurer.trainers.timing import PHASES

    arms = list(res["arms"])
    lines = ["| phase | " + " | ".join(arms) + " |", "|---|" + "---|" * len(arms)]
    for phase in (*PHASES, "other"):
        cells = []
        for arm in arms:
            r = res["arms"][arm]
            sec = r["batch_s"] - sum(r["phases"].values()) if phase == "other" else r["phases"].get(phase)
            if phase == "other" and sec is not None and sec < 0:  # novelty_concurrent: ppo and estimator overlap
                cells.append(f"{sec:.3f} s (phases overlap)")
                continue
            cells.append("-" if sec is None else f"{sec:.3f} s ({sec / r['batch_s']:.0%})")
        if any(c != "-" for c in cells):
            lines.append(f"| {phase} | " + " | ".join(cells) + " |")
    lines.append("| batch | " + " | ".join(f"{res['arms'][a]['batch_s']:.3f} s" for a in arms) + " |")
    lines.append("| SPS | " + " | ".join(f"{res['arms'][a]['steady_sps']:.0f}" for a in arms) + " |")
    return "\n".join(lines)


#: the collector configurations of ``--collectors`` (recipe overrides)
COLLECTORS = {
    "single": ["collector=single"],
    "multi_fork_2": ["collector=multi", "num_workers=2", "mp_start_method=fork"],
    "multi_spawn_2": ["collector=multi", "num_workers=2", "mp_start_method=spawn"],
    "async": ["collector=async"],
    "ray_1": ["collector=ray", "num_collectors=1"],
    "ray_2": ["collector=ray", "num_collectors=2"],
}


def collectors(env: str, novelty: str, num_envs: int, steps: int, batches: int, rounds: int) -> dict:
    """SPS and learner update time of every collector configuration, at the
    same envs and batch, in alternating rounds (each configuration once per
    round, so a noisy window hits all of them), and the projection.

    The recipe is synchronous: a batch takes its collection time plus the
    learner's update time, ``frames / sps = t_collect + t_update``. A
    collector's envs produce ``frames / t_collect`` frames per second however
    many collectors run beside it on their own cores, while one learner
    consumes at most ``frames / t_update``. So one learner keeps about
    ``t_collect / t_update`` collectors busy if collection and update overlap
    (an asynchronous collector), and ``num_envs`` scales to that many times the
    measured envs."""
    runs = {name: [] for name in COLLECTORS}
    for _ in range(rounds):
        for name, overrides in COLLECTORS.items():
            runs[name].append(
                run(
                    {
                        "kind": "recipe",
                        "novelty": novelty,
                        "num_envs": num_envs,
                        "batches": batches,
                        "steps": steps,
                        "env": env,
                        "collector": overrides,
                    }
                )
            )
    frames = num_envs * steps
    out = {
        "settings": {
            "env": env,
            "novelty": novelty,
            "num_envs": num_envs,
            "rollout_steps": steps,
            "batches": batches,
            "rounds": rounds,
            "set": EXTRA,
        },
        "configs": {},
    }
    for name, rs in runs.items():
        sps = [r["steady_sps"] for r in rs]
        update = sum(r["update_s"] for r in rs) / len(rs)
        mean = sum(sps) / len(sps)
        out["configs"][name] = {
            "overrides": COLLECTORS[name],
            "sps": sps,
            "sps_mean": mean,
            "update_s": update,
            "collect_s": frames / mean - update,
            "vs_single": mean / (sum(r["steady_sps"] for r in runs["single"]) / rounds),
        }
    single = out["configs"]["single"]
    per_learner = single["collect_s"] / single["update_s"]
    out["projection"] = {
        "collect_fps_per_collector": frames / single["collect_s"],
        "learner_fps": frames / single["update_s"],
        "collectors_per_learner": per_learner,
        "envs_per_learner": per_learner * num_envs,
    }
    return out


def _collectors_table(res: dict) -> str:
    s = res["settings"]
    lines = [
        f"{s['env']}, novelty={s['novelty']}, {s['num_envs']} envs x {s['rollout_steps']} steps, "
        f"{s['batches']} batches, {s['rounds']} rounds",
        "| collector | SPS per round | mean | vs single | update s/batch | collection s/batch |",
        "|---|---|---|---|---|---|",
    ]
    for name, c in res["configs"].items():
        lines.append(
            f"| {name} | {', '.join(f'{x:.0f}' for x in c['sps'])} | {c['sps_mean']:.0f} | {c['vs_single']:.2f} | "
            f"{c['update_s']:.2f} | {c['collect_s']:.2f} |"
        )
    p = res["projection"]
    lines.append(
        f"\none collector of {s['num_envs']} envs: {p['collect_fps_per_collector']:.0f} frames/s collected; "
        "the learner: "
        f"{p['learner_fps']:.0f} frames/s updated; it keeps {p['collectors_per_learner']:.1f} such collectors "
        f"({p['envs_per_learner']:.0f} envs) busy"
    )
    return "\n".join(lines)


def _child(spec: dict) -> None:
    import torch

    torch.manual_seed(0)
    fn = {"env_only": _env_only, "env_only_ale_vector": _env_only_ale_vector, "recipe": _recipe, "phases": _phases}[
        spec["kind"]
    ]
    args = {k: v for k, v in spec.items() if k != "kind"}
    res = fn(**args)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("RESULT " + json.dumps(res))


#: recipe keys every recipe run of this invocation gets (``--device``, ``--set``), and those only the runs with an
#: estimator get (``--bonus-set``: keys such as novelty_concurrent that plain PPO refuses)
EXTRA: list[str] = []
BONUS_EXTRA: list[str] = []


def _has_estimator(spec: dict) -> bool:
    if spec["kind"] == "recipe":
        return spec["novelty"] != "none"
    return "novelty=none" not in spec.get("overrides", [])


def run(spec: dict) -> dict:
    if spec["kind"] in ("recipe", "phases"):
        extra = [*EXTRA, *(BONUS_EXTRA if _has_estimator(spec) else [])]
        if extra:
            spec = {**spec, "extra": extra}
    proc = subprocess.run(
        [sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True, cwd=ROOT
    )
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return {**spec, **json.loads(line[7:])}
    raise RuntimeError(f"benchmark child {spec} failed:\n{proc.stderr[-3000:]}")


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None)
    p.add_argument("--quick", action="store_true")
    p.add_argument(
        "--env", default="montezuma", help="the task (the AtariVectorEnv bound is measured for montezuma only)"
    )
    p.add_argument("--batches", type=int, default=None, help="batches a configuration (default 4, --quick 2)")
    p.add_argument("--no-scaling", action="store_true", help="skip the num_envs scaling rows")
    p.add_argument(
        "--collectors",
        action="store_true",
        help="only the collector comparison (single, multi fork/spawn, ray 1/2) and its projection",
    )
    p.add_argument(
        "--profile", action="store_true", help="only the seconds per phase of a batch, per arm (PROFILE_ARMS)"
    )
    p.add_argument("--novelty", default="bigan", help="--collectors: the estimator")
    p.add_argument("--rounds", type=int, default=2, help="--collectors: alternating rounds")
    p.add_argument("--device", default=None, help="the recipe runs' device (cpu, cuda): the learner's, envs on CPU")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="recipe keys for every recipe run")
    p.add_argument(
        "--bonus-set", nargs="+", default=[], metavar="KEY=VALUE", help="recipe keys for the runs with an estimator"
    )
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        _child(json.loads(args.child))
        return {}
    EXTRA[:] = [*([f"device={args.device}"] if args.device else []), *args.set]
    BONUS_EXTRA[:] = args.bonus_set
    if EXTRA or BONUS_EXTRA:  # a bad key fails here, before any run starts
        from torchrl_adventurer.config import parse_overrides

        parse_overrides(list(EXTRA))
        parse_overrides(["novelty=rnd", *EXTRA, *BONUS_EXTRA])
    if args.profile:
        steps, envs = (32, 4) if args.quick else (128, 16)
        batches = args.batches or (2 if args.quick else 6)
        res = {
            "settings": {
                "env": args.env,
                "num_envs": envs,
                "rollout_steps": steps,
                "batches": batches,
                "set": EXTRA,
                "bonus_set": BONUS_EXTRA,
            },
            "command": "python benchmarks/pipeline.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "arms": {
                name: run(
                    {
                        "kind": "phases",
                        "overrides": o,
                        "num_envs": envs,
                        "batches": batches,
                        "steps": steps,
                        "env": args.env,
                    }
                )
                for name, o in PROFILE_ARMS.items()
            },
        }
        print(_profile_table(res))
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=2))
        return res
    if args.collectors:
        steps, envs = (32, 4) if args.quick else (128, 16)
        res = collectors(
            args.env,
            args.novelty,
            envs,
            steps,
            args.batches or (2 if args.quick else 5),
            1 if args.quick else args.rounds,
        )
        res["command"] = "python benchmarks/pipeline.py " + " ".join(argv if argv is not None else sys.argv[1:])
        print(_collectors_table(res))
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=2))
        return res
    steps, batches = (32, 2) if args.quick else (128, 4)
    batches = args.batches or batches
    envs = 4 if args.quick else 16
    atari = args.env == "montezuma"
    res: dict = {
        "settings": {
            "env": args.env,
            "rollout_steps": steps,
            "batches": batches,
            "num_envs": envs,
            "ppo": "4 epochs x 4 minibatches",
            "set": EXTRA,
            "bonus_set": BONUS_EXTRA,
        }
    }
    res["env_only"] = run({"kind": "env_only", "num_envs": envs, "batches": batches, "steps": steps, "env": args.env})
    # the C++ vector env bound exists for Atari only; elsewhere our env-only rate stands in
    res["env_only_ale_vector"] = (
        run({"kind": "env_only_ale_vector", "num_envs": envs, "batches": batches, "steps": steps})
        if atari
        else res["env_only"]
    )
    res["methods"] = {
        name: run(
            {"kind": "recipe", "novelty": nov, "num_envs": envs, "batches": batches, "steps": steps, "env": args.env}
        )
        for name, nov in (("ppo", "none"), ("ppo_rnd", "rnd"), ("ppo_adventurer", "bigan"))
    }
    for r in res["methods"].values():
        r["fraction_of_env_only"] = r["sps"] / res["env_only"]["sps"]
        r["fraction_of_ale_vector_env_only"] = r["sps"] / res["env_only_ale_vector"]["sps"]
    res["methods"]["ppo_adventurer"]["vs_ppo_rnd"] = (
        res["methods"]["ppo_adventurer"]["sps"] / res["methods"]["ppo_rnd"]["sps"]
    )
    scale = [] if args.no_scaling or not atari else [1, 2] if args.quick else [1, 2, 4, 8, 16]
    res["scaling"] = {
        "env_only": {
            n: run({"kind": "env_only", "num_envs": n, "batches": batches, "steps": steps})["sps"] for n in scale
        },
        "ppo_adventurer": {
            n: run({"kind": "recipe", "novelty": "bigan", "num_envs": n, "batches": batches, "steps": steps})["sps"]
            for n in scale
        },
    }
    ale = res["env_only_ale_vector"]
    lines = [
        "| method | SPS | fraction of env-only | fraction of AtariVectorEnv env-only | peak RSS MB |",
        "|---|---|---|---|---|",
        f"| env only (random policy, our vector env) | {res['env_only']['sps']:.0f} | 1.00 | "
        f"{res['env_only']['sps'] / ale['sps']:.2f} | {res['env_only']['peak_rss_mb']:.0f} |",
        *(
            [
                f"| env only (random policy, ale-py AtariVectorEnv) | {ale['sps']:.0f} | | 1.00 | "
                f"{ale['peak_rss_mb']:.0f} |"
            ]
            if atari
            else []
        ),
    ]
    for name, r in res["methods"].items():
        lines.append(
            f"| {name} | {r['sps']:.0f} | {r['fraction_of_env_only']:.2f} | "
            f"{r['fraction_of_ale_vector_env_only']:.2f} | {r['peak_rss_mb']:.0f} |"
        )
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
