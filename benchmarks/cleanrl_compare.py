"""Our recipe beside CleanRL's PPO and PPO + RND on Montezuma, in one window.

    python benchmarks/cleanrl_compare.py --cleanrl-dir DIR --cleanrl-python PY --json results/cleanrl_compare.json

CleanRL is not part of this project and none of its code is here. Procedure
(so anyone can repeat it): CleanRL's ``cleanrl/ppo_atari_envpool.py`` and
``cleanrl/ppo_rnd_envpool.py`` in ``DIR``, run by the interpreter ``PY`` of a
venv with envpool 1.2.5 (whose env is gymnasium-style: the scripts'
``RecordEpisodeStatistics`` adapted to the 5-tuple step, ``done = terminated
or truncated``, and the read-only ``num_envs`` / ``single_*_space`` attributes
no longer assigned; nothing algorithmic changed), with ``--env-id
MontezumaRevenge-v5 --num-envs 16 --num-steps 128`` on the CPU (``--no-cuda``,
or ``--cuda False`` for the argparse versions). The issue named CleanRL commit
fe8d8a0; the copies at hand were ``ppo_atari_envpool.py`` at 71eb95f and
``ppo_rnd_envpool.py`` at 58318ec (the results JSON records what was run). Our recipe runs
``env=montezuma num_envs=16 rollout_steps=128`` with ``novelty=none``, ``rnd``
and ``bigan``, and again for each ``--variant LABEL=KEY=VALUE[,KEY=VALUE...]``
with those recipe keys (rows ``ours_<arm>_<LABEL>``), e.g.
``--variant bf16=compute_dtype=bfloat16``. Every run does ``--iterations``
batches of 2,048 steps, one after another, nothing else on the machine.

A window is read only if its ratios held through it: every configuration
runs once per round, ``--rounds`` rounds (default 2), the order the same in
each. Each row gives its rounds' rates, their median (``sps``) and their
spread ((max - min) / min); each ratio is computed in every round
(``ratio_rounds``) and reported as their median (``ratios``). The machine (a
VM) changes speed over tens of minutes: a slowdown that hits every row of a
round alike moves the rows (listed in ``settings.speed_moved``) but not the
ratios, one that hits some rows and not others moves the ratios.
``settings.readable`` is false (the ratios named in ``settings.unsteady``)
when any ratio's rounds differ by more than ``--max-spread`` (default 0.10).

SPS: our ``time/sps`` (collection and updates, the normaliser warm-up
excluded); CleanRL's rate over its iterations after the first (its printed
``SPS`` counts from before its 50 x 128-step normaliser warm-up, so it is
recovered from two prints: steps / seconds between the 2nd and the last).
The estimator schedules match: CleanRL's RND takes its predictor loss in each
of 4 epochs x 4 minibatches (16 steps a batch, on 25 % of each minibatch), our
``NoveltyTrainer.update`` 16 steps on 25 % of the batch per epoch.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STEPS_PER_BATCH = 16 * 128


def _cpu_flag(python: str, script: Path) -> list[str]:
    """CleanRL's tyro scripts take ``--no-cuda``, its older argparse ones ``--cuda False``."""
    helptext = subprocess.run([python, str(script), "--help"], capture_output=True, text=True).stdout
    return ["--no-cuda"] if "--no-cuda" in helptext else ["--cuda", "False"]


def cleanrl_sps(python: str, script: Path, iterations: int) -> dict:
    """Steps per second between CleanRL's 2nd and last ``SPS:`` prints."""
    with tempfile.TemporaryDirectory() as cwd:
        cmd = [
            python,
            str(script),
            "--env-id",
            "MontezumaRevenge-v5",
            "--num-envs",
            "16",
            "--num-steps",
            "128",
            "--total-timesteps",
            str(iterations * STEPS_PER_BATCH),
            *_cpu_flag(python, script),
        ]
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"{script.name} failed:\n{proc.stderr[-2000:]}")
    prints = [int(v) for v in re.findall(r"^SPS: (\d+)", proc.stdout, re.M)]
    if len(prints) < 3:
        raise RuntimeError(f"{script.name} printed {len(prints)} SPS lines; raise --iterations")
    # print k (1-based) comes after k batches: elapsed_k = k * batch / SPS_k
    k1, k2 = 2, len(prints)
    t1, t2 = k1 * STEPS_PER_BATCH / prints[k1 - 1], k2 * STEPS_PER_BATCH / prints[k2 - 1]
    return {"sps": (k2 - k1) * STEPS_PER_BATCH / (t2 - t1), "printed_sps_last": prints[-1], "iterations": len(prints)}


def ours_sps(novelty: str, iterations: int, keys: tuple[str, ...] = ()) -> dict:
    from torchrl_adventurer.plotting import read_scalar

    with tempfile.TemporaryDirectory() as out:
        args = [
            f"novelty={novelty}",
            "env=montezuma",
            "num_envs=16",
            "rollout_steps=128",
            f"total_frames={iterations * STEPS_PER_BATCH}",
            f"output_dir={out}",
            "progress=false",
            "eval_every=0",
            "checkpoint_every=100000",
            *keys,
        ]
        subprocess.run(
            [sys.executable, str(ROOT / "recipes" / "ppo_adventurer.py"), *args],
            check=True,
            cwd=ROOT,
            capture_output=True,
        )
        rows = read_scalar(out, "time/sps")
    return {"sps": float(rows[-1, 1]), "iterations": len(rows), **({"keys": list(keys)} if keys else {})}


def parse_variant(text: str) -> tuple[str, tuple[str, ...]]:
    """``LABEL=KEY=VALUE[,KEY=VALUE...]`` -> ``(LABEL, ("KEY=VALUE", ...))``."""
    label, _, keys = text.partition("=")
    pairs = tuple(k for k in keys.split(",") if k)
    if not label.isidentifier() or not pairs or not all("=" in k for k in pairs):
        raise argparse.ArgumentTypeError(
            f"--variant {text!r}: write LABEL=KEY=VALUE[,KEY=VALUE...], e.g. bf16=compute_dtype=bfloat16"
        )
    return label, pairs


def _spread(values: list[float]) -> float:
    return (max(values) - min(values)) / min(values)


def summarise_rounds(runs: list[dict]) -> dict:
    """One configuration's rounds -> its row: the last round's fields, ``rounds`` (each
    round's SPS), ``sps`` (their median) and ``spread`` ((max - min) / min)."""
    rates = [r["sps"] for r in runs]
    return {**runs[-1], "sps": statistics.median(rates), "rounds": rates, "spread": _spread(rates)}


def ratios(sps: dict[str, float], suffixes: tuple[str, ...]) -> dict[str, float]:
    """Our arms against CleanRL's and against each other, from one rate per row (``sps[name]``),
    for the base rows (suffix "") and each variant's."""
    out = {}
    for suffix in suffixes:
        ppo, rnd, adv = (sps[f"ours_{arm}{suffix}"] for arm in ("ppo", "ppo_rnd", "ppo_adventurer"))
        out.update(
            {
                f"ours_ppo{suffix} / cleanrl_ppo": ppo / sps["cleanrl_ppo"],
                f"ours_ppo_rnd{suffix} / cleanrl_ppo_rnd": rnd / sps["cleanrl_ppo_rnd"],
                f"ours_ppo_adventurer{suffix} / cleanrl_ppo_rnd": adv / sps["cleanrl_ppo_rnd"],
                f"ours_ppo_adventurer{suffix} / ours_ppo_rnd{suffix}": adv / rnd,
            }
        )
    return out


def read_window(rows: dict[str, dict], suffixes: tuple[str, ...], max_spread: float) -> dict:
    """The rows' rounds -> each ratio per round (``ratio_rounds``), their medians
    (``ratios``) and whether the window can be read: every ratio's rounds within
    ``max_spread`` of each other (``unsteady``: those that are not), with more than one
    round; ``speed_moved``: the rows whose own rates moved by more than ``max_spread``."""
    n = len(next(iter(rows.values()))["rounds"])
    per_round = [ratios({name: row["rounds"][k] for name, row in rows.items()}, suffixes) for k in range(n)]
    ratio_rounds = {name: [r[name] for r in per_round] for name in per_round[0]}
    unsteady = [name for name, vals in ratio_rounds.items() if _spread(vals) > max_spread]
    return {
        "readable": n > 1 and not unsteady,
        "unsteady": unsteady,
        "speed_moved": [name for name, row in rows.items() if row["spread"] > max_spread],
        "ratio_rounds": ratio_rounds,
        "ratios": {name: statistics.median(vals) for name, vals in ratio_rounds.items()},
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--cleanrl-dir", required=True, help="folder with CleanRL's ppo_atari_envpool.py and ppo_rnd_envpool.py"
    )
    p.add_argument(
        "--cleanrl-python", required=True, help="python of a venv with envpool, gym and CleanRL's requirements"
    )
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--rounds", type=int, default=2, help="every configuration once per round, in the same order")
    p.add_argument(
        "--max-spread",
        type=float,
        default=0.10,
        help="a ratio whose rounds differ by more than this fraction makes the window unreadable",
    )
    p.add_argument(
        "--cleanrl-commits",
        default="",
        help="what was run, recorded in the JSON (e.g. 'ppo_atari_envpool 71eb95f, ppo_rnd_envpool 58318ec')",
    )
    p.add_argument(
        "--variant",
        type=parse_variant,
        action="append",
        default=[],
        metavar="LABEL=KEY=VALUE[,KEY=VALUE...]",
        help="our three arms again with these recipe keys, rows ours_<arm>_<LABEL>",
    )
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.rounds < 1 or args.iterations < 3:
        p.error(f"--rounds must be at least 1 and --iterations at least 3, got {args.rounds} and {args.iterations}")
    d = Path(args.cleanrl_dir)
    python, n = args.cleanrl_python, args.iterations
    configs = {
        "cleanrl_ppo": lambda: cleanrl_sps(python, d / "ppo_atari_envpool.py", n),
        "ours_ppo": lambda: ours_sps("none", n),
        "cleanrl_ppo_rnd": lambda: cleanrl_sps(python, d / "ppo_rnd_envpool.py", n),
        "ours_ppo_rnd": lambda: ours_sps("rnd", n),
        "ours_ppo_adventurer": lambda: ours_sps("bigan", n),
    }
    for label, keys in args.variant:
        for arm, novelty in (("ppo", "none"), ("ppo_rnd", "rnd"), ("ppo_adventurer", "bigan")):
            configs[f"ours_{arm}_{label}"] = lambda novelty=novelty, keys=keys: ours_sps(novelty, n, keys)
    runs = {name: [] for name in configs}
    for r in range(args.rounds):
        for name, run in configs.items():
            runs[name].append(run())
            print(f"round {r + 1}/{args.rounds} {name}: {runs[name][-1]['sps']:.1f} SPS", file=sys.stderr, flush=True)
    rows = {name: summarise_rounds(r) for name, r in runs.items()}
    window = read_window(rows, ("", *(f"_{label}" for label, _ in args.variant)), args.max_spread)
    res = {
        "settings": {
            "env": "MontezumaRevenge-v5",
            "num_envs": 16,
            "num_steps": 128,
            "iterations": n,
            "rounds": args.rounds,
            "max_spread": args.max_spread,
            "readable": window["readable"],
            "unsteady": window["unsteady"],
            "speed_moved": window["speed_moved"],
            "cleanrl_commits": args.cleanrl_commits,
        },
        **rows,
        "ratio_rounds": window["ratio_rounds"],
        "ratios": window["ratios"],
    }
    print(json.dumps(res, indent=2))
    if window["unsteady"]:
        print(
            f"warning: ratios moved between rounds ({', '.join(window['unsteady'])} by more than "
            f"{args.max_spread:.0%}): do not read them",
            file=sys.stderr,
        )
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
