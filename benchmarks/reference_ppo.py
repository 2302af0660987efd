"""Our PPO beside a reference PPO (stable-baselines3's) on goal-based MuJoCo tasks, same budget and seeds.

    bash benchmarks/reference_ppo_venv.sh                      # .venv-sb3: stable-baselines3 2.9.2, its own venv
    .venv-sb3/bin/python benchmarks/reference_ppo.py sb3 --env FetchReach-v4 --frames 200000 --seeds 0 1 2 \\
        --out runs/reference_ppo
    .venv/bin/python benchmarks/reference_ppo.py ours --env FetchReach-v4 --frames 200000 --seeds 0 1 2 \\
        --out runs/reference_ppo
    .venv/bin/python benchmarks/reference_ppo.py random --env FetchReach-v4 --episodes 200   # the floor
    .venv/bin/python benchmarks/reference_ppo.py compare --env FetchReach-v4 --root runs/reference_ppo \\
        --json results/reference_ppo/fetch_reach.json --floor results/reference_ppo/fetch_reach_random.json

stable-baselines3 is not part of the project: the ``sb3`` command runs in its own venv and imports
nothing of this package (none of its code is here). Its PPO runs with its documented defaults for
continuous control (``PPO("MlpPolicy")``: 10 epochs of minibatches of 64, lr 3e-4, gamma 0.99, GAE
0.95, clip 0.2) on 8 envs x 256 steps (2,048 steps an update, its default batch), observations and
rewards normalised by ``VecNormalize`` (RL Zoo's setting for MuJoCo tasks), the env's sparse reward
and the same flat observation as ours (``observation``, ``desired_goal``, ``achieved_goal``
concatenated). Each finished episode's ``is_success`` is logged with the step count. Ours runs the
recipe with ``novelty=none`` and the task's defaults; its ``train/success_rate`` is read from the
run's CSV. ``compare`` bins both into ``--bin`` frame windows and reports the IQM over seeds
[95 % bootstrap CI] per window, and the last window's per-seed values.

``sb3`` and ``ours`` skip a seed that is finished (under ``--out``, or under ``--export`` when given)
and resume an unfinished one from its checkpoint. An ``sb3`` run keeps one every
``SB3_CHECKPOINT_EVERY`` updates (its policy and optimiser, ``VecNormalize``'s statistics and the
episodes logged up to it); a resumed run starts new episodes in every env from a new env seed, so it
is another draw from the reference, not the uninterrupted run's continuation, and its ``run.json``
lists the steps it resumed at. ``--export DIR`` copies each finished run's curves (not its checkpoint) to
``DIR/ENV/{sb3,ours}/seedN``, where ``compare --root DIR/ENV`` reads them. The grid lanes run these as
cells ``reference:{sb3,ours}:ENV_ID:SEED:FRAMES`` (``scripts/run_grid.sh``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("observation", "desired_goal", "achieved_goal")
SB3_SETTINGS = {"n_envs": 8, "n_steps": 256, "normalize": "VecNormalize(norm_obs=True, norm_reward=True)"}
#: an SB3 run's checkpoint interval, in updates (51,200 steps of 2,048): what a killed run loses at most
SB3_CHECKPOINT_EVERY = 25


def keep_episodes_upto(path: Path, rows: int) -> None:
    """Cut an SB3 run's ``episodes.csv`` back to its first ``rows`` rows, the episodes its checkpoint
    had logged (those logged after it are played again from the checkpoint)."""
    if not path.is_file():
        if rows:
            raise SystemExit(f"{path} is missing but its checkpoint logged {rows} episodes: delete the run's folder")
        return
    lines = path.read_text().splitlines(keepends=True)
    if len(lines) < rows:
        raise SystemExit(f"{path} has {len(lines)} episodes but its checkpoint logged {rows}: delete the run's folder")
    path.write_text("".join(lines[:rows]))


def sb3_checkpoint(dest: Path, env_id: str, seed: int) -> dict | None:
    """The state of an unfinished SB3 run under ``dest`` (``checkpoint.json``), or None when it has none;
    a checkpoint of another task or seed is refused."""
    state = dest / "checkpoint.json"
    if not state.is_file():
        return None
    saved = json.loads(state.read_text())
    if (saved["env"], saved["seed"]) != (env_id, seed):
        raise SystemExit(
            f"{state} is of {saved['env']} seed {saved['seed']}, not {env_id} seed {seed}: "
            f"delete {dest} or choose another --out"
        )
    return saved


def run_sb3(env_id: str, frames: int, seed: int, out: Path) -> Path:
    import gymnasium as gym
    import gymnasium_robotics
    import numpy as np
    import stable_baselines3
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    gym.register_envs(gymnasium_robotics)

    class Flat(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            dim = sum(int(np.prod(env.observation_space[k].shape)) for k in KEYS)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)

        def observation(self, obs):
            return np.concatenate([np.asarray(obs[k], np.float32).ravel() for k in KEYS])

    class Successes(BaseCallback):
        """Logs each finished episode's ``is_success`` with the step count, and keeps the checkpoint."""

        def __init__(self, path: Path, rows: int, resumed_at: list[int], saved_at: int):
            super().__init__()
            self.file = path.open("a", newline="")
            self.writer = csv.writer(self.file)
            self.rows, self.resumed_at, self.saved_at = rows, resumed_at, saved_at

        def _on_step(self) -> bool:
            for done, info in zip(self.locals["dones"], self.locals["infos"]):
                if done:
                    self.writer.writerow([self.num_timesteps, float(info.get("is_success", 0.0))])
                    self.rows += 1
            return True

        def _on_rollout_start(self) -> None:  # after an update: the policy and statistics of a clean resume point
            if self.num_timesteps - self.saved_at >= SB3_CHECKPOINT_EVERY * model.n_steps * venv.num_envs:
                self.save()

        def save(self) -> None:
            self.file.flush()
            os.fsync(self.file.fileno())
            params, stats = dest / "checkpoint.pt.tmp", dest / "vecnormalize.npz.tmp"
            torch.save({"num_timesteps": self.num_timesteps, "parameters": model.get_parameters()}, params)
            with stats.open("wb") as f:
                np.savez(
                    f,
                    num_timesteps=self.num_timesteps,
                    **{
                        f"{name}_{k}": getattr(getattr(venv, name), k) for name in RMS for k in ("mean", "var", "count")
                    },
                )
            state = {"env": env_id, "seed": seed, "num_timesteps": self.num_timesteps, "episodes": self.rows}
            (dest / "checkpoint.json.tmp").write_text(json.dumps({**state, "resumed_at": self.resumed_at}))
            for tmp in (params, stats, dest / "checkpoint.json.tmp"):  # checkpoint.json last: it names the others
                tmp.replace(tmp.with_suffix(""))
            self.saved_at = self.num_timesteps

        def _on_training_end(self) -> None:
            self.file.close()

    RMS = ("obs_rms", "ret_rms")
    torch.set_num_threads(1)
    dest = out / "sb3" / f"seed{seed}"
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "run.json").unlink(missing_ok=True)  # a run.json marks a finished run
    saved = sb3_checkpoint(dest, env_id, seed)
    done = 0 if saved is None else saved["num_timesteps"]
    venv = VecNormalize(  # a resumed run's envs start new episodes from a seed of their own
        make_vec_env(lambda: Flat(gym.make(env_id)), n_envs=SB3_SETTINGS["n_envs"], seed=seed + done),
        norm_obs=True,
        norm_reward=True,
    )
    model = PPO("MlpPolicy", venv, n_steps=SB3_SETTINGS["n_steps"], seed=seed + done, device="cpu", verbose=0)
    if saved is None:
        (dest / "episodes.csv").unlink(missing_ok=True)
        resumed_at = []
    else:
        params = torch.load(dest / "checkpoint.pt", weights_only=True)
        with np.load(dest / "vecnormalize.npz", allow_pickle=False) as stats:
            if params["num_timesteps"] != done or int(stats["num_timesteps"]) != done:
                raise SystemExit(f"{dest}: the checkpoint's files are of different steps: delete the folder")
            for name in RMS:
                for k in ("mean", "var", "count"):
                    setattr(
                        getattr(venv, name),
                        k,
                        stats[f"{name}_{k}"].copy() if k != "count" else float(stats[f"{name}_{k}"]),
                    )
        model.set_parameters(params["parameters"], exact_match=True, device="cpu")
        model.num_timesteps = done
        keep_episodes_upto(dest / "episodes.csv", saved["episodes"])
        resumed_at = [*saved["resumed_at"], done]
        print(f"sb3 {env_id} seed {seed}: resumed at {done:,} steps", flush=True)
    log = Successes(dest / "episodes.csv", 0 if saved is None else saved["episodes"], resumed_at, saved_at=done)
    model.learn(total_timesteps=frames - done, callback=log, reset_num_timesteps=saved is None)
    info = {
        "env": env_id,
        "frames": frames,
        "seed": seed,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "settings": {
            **SB3_SETTINGS,
            **{k: getattr(model, k) for k in ("batch_size", "n_epochs", "gamma", "gae_lambda", "ent_coef")},
            "learning_rate": float(model.learning_rate),
            "clip_range": float(model.clip_range(1.0)),
        },
        "resumed_at": resumed_at,
    }
    (dest / "run.json").write_text(json.dumps(info, indent=2))
    for name in ("checkpoint.json", "checkpoint.pt", "vecnormalize.npz"):  # finished: run.json marks it
        (dest / name).unlink(missing_ok=True)
    return dest


def random_success(env_id: str, episodes: int, seed: int = 0) -> float:
    """The share of episodes uniform-random actions succeed in (``info["is_success"]`` at the episode's end)."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env = gym.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    wins = 0
    for _ in range(episodes):
        env.reset()
        done, info = False, {}
        while not done:
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            done = terminated or truncated
        wins += bool(info.get("is_success", 0.0))
    env.close()
    return wins / episodes


def frames_done(run: Path, impl: str) -> int:
    """The frames a run (or its export) finished: ``run.json``'s for SB3, the last logged batch's for ours."""
    if impl == "sb3":
        info = run / "run.json"
        return int(json.loads(info.read_text())["frames"]) if info.is_file() else 0
    sps = run / "csv" / "scalars" / "time" / "sps.csv"
    if not sps.is_file():
        return 0
    rows = [r for r in csv.reader(sps.open()) if r]
    return int(float(rows[-1][0])) if rows else 0


#: what an export keeps of a run: SB3's episodes and settings; our recipe's config and training curves
EXPORTED = {
    "sb3": ("episodes.csv", "run.json"),
    "ours": ("config.json", "run_info.json", "csv/scalars/train", "csv/scalars/time/sps.csv"),
}


def export_run(run: Path, dest: Path, impl: str) -> Path:
    import shutil

    for name in EXPORTED[impl]:
        src, to = run / name, dest / name
        if src.is_dir():
            shutil.copytree(src, to, dirs_exist_ok=True)
        elif src.is_file():
            to.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, to)
    return dest


def run_cell(impl: str, env_id: str, frames: int, seed: int, out: Path, export: Path | None, extra: list[str]) -> str:
    """Run one seed unless it is finished: ``"exported"`` (the export holds it), ``"done"`` (``out``
    does; exported now) or ``"ran"``."""
    dest = out / env_id / impl / f"seed{seed}"
    done_at = None if export is None else export / env_id / impl / f"seed{seed}"
    if done_at is not None and frames_done(done_at, impl) >= frames:
        return "exported"
    if frames_done(dest, impl) >= frames:
        status = "done"
    elif impl == "sb3":
        status = "ran"
        run_sb3(env_id, frames, seed, out / env_id)
    else:
        status = "ran"
        run_ours(env_id, frames, seed, out / env_id, extra)
    if done_at is not None:
        export_run(dest, done_at, impl)
    return status


def run_ours(env_id: str, frames: int, seed: int, out: Path, extra: list[str]) -> Path:
    """Our recipe's plain PPO on ``env_id``, resumed from its checkpoint if an earlier start left one."""
    dest = out / "ours" / f"seed{seed}"
    ckpt = dest / "checkpoint.pt"
    cmd = [
        sys.executable,
        str(ROOT / "recipes" / "ppo_adventurer.py"),
        f"env={env_id}",
        "novelty=none",
        f"seed={seed}",
        f"total_frames={frames}",
        "eval_every=0",
        "progress=false",
        f"output_dir={dest}",
        *extra,
        *([f"resume={ckpt}"] if ckpt.is_file() else []),
    ]
    subprocess.run(cmd, check=True, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return dest


def _episodes_sb3(run: Path) -> list[tuple[int, float]]:
    with (run / "episodes.csv").open() as f:
        return [(int(a), float(b)) for a, b in csv.reader(f)]


def _batches_ours(run: Path) -> list[tuple[int, float]]:
    with (run / "csv" / "scalars" / "train" / "success_rate.csv").open() as f:
        return [(int(float(a)), float(b)) for a, b in csv.reader(f)]


def _plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    width = report["bin"]
    for arm in report["arms"]:
        label = (
            "stable-baselines3 PPO"
            if arm == "sb3"
            else f"ours (PPO, novelty=none){'' if arm == 'ours' else ', ' + arm}"
        )
        rows = report["arms"][arm]["iqm_ci"]
        xs = [report["frames"] if i == len(rows) - 1 else (i + 1) * width for i, r in enumerate(rows) if r is not None]
        mid = [r[0] for r in rows if r is not None]
        lo = [r[1] for r in rows if r is not None]
        hi = [r[2] for r in rows if r is not None]
        n = len(report["arms"][arm]["seeds"])
        ax.plot(xs, mid, label=f"{label}, {n} seed{'s' if n > 1 else ''}")
        ax.fill_between(xs, lo, hi, alpha=0.25)
    if "random_floor" in report:
        f = report["random_floor"]
        label = f"uniform-random actions ({f['episodes']} episodes)"
        ax.axhline(f["success"], color="gray", ls="--", lw=1, label=label)
    ax.set_xlabel("frames")
    ax.set_ylabel("training success (IQM, 95 % CI)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{report['env']}, {'dense' if 'Dense' in report['env'] else 'sparse'} reward", fontsize=9)
    ax.legend(fontsize=8, loc="center right")  # the curves sit at 0 or rise to 1 on the left
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


#: the recipe settings a comparison records of each of our arms (from its first seed's config.json)
OURS_SETTINGS = (
    "num_envs",
    "rollout_steps",
    "num_minibatches",
    "ppo_epochs",
    "lr",
    "gamma_ext",
    "lmbda",
    "clip_epsilon",
    "entropy_coef",
    "policy_obs_norm",
    "policy_scale",
)


def compare(
    env_id: str,
    root: Path,
    width: int,
    out_json: Path,
    *,
    ours: dict[str, Path] | None = None,
    floor: Path | None = None,
) -> dict:
    """SB3's runs under ``root / "sb3"`` beside ours: ``root / "ours"``, or each folder of ``ours``
    (label -> folder of ``seed*`` recipe runs, e.g. our PPO under several settings). ``floor``: the
    JSON of ``reference_ppo.py random`` (on this task's success test), drawn and recorded as the
    uniform-random floor."""
    import numpy as np
    import torch
    from torchrl.collectors import bootstrap_estimate

    from torchrl_adventurer.plotting import window_means

    def iqm_ci(values) -> list[float]:
        est = bootstrap_estimate(
            torch.tensor(values, dtype=torch.float64), statistic="iqm", generator=torch.Generator().manual_seed(0)
        )
        return [float(est["estimate"]), float(est["ci_low"]), float(est["ci_high"])]

    arms = {"sb3": (root / "sb3", _episodes_sb3)}
    arms.update({label: (path, _batches_ours) for label, path in (ours or {"ours": root / "ours"}).items()})
    points, settings = {}, {}
    for arm, (folder, read) in arms.items():
        runs = sorted(folder.glob("seed*"))
        if not runs:
            kind = "sb3" if arm == "sb3" else "ours"
            raise SystemExit(f"no {arm} runs under {folder}: run `reference_ppo.py {kind}` first")
        points[arm] = {r.name: read(r) for r in runs}
        if (runs[0] / "config.json").is_file():
            saved = json.loads((runs[0] / "config.json").read_text())
            settings[arm] = {k: saved[k] for k in OURS_SETTINGS if k in saved}
    frames = max(p[-1][0] for runs in points.values() for p in runs.values())  # both arms on one grid of windows
    curves = {arm: {name: window_means(p, width, frames) for name, p in runs.items()} for arm, runs in points.items()}
    report = {"env": env_id, "frames": frames, "bin": width, "arms": {}}
    if floor is not None:
        report["random_floor"] = json.loads(floor.read_text())
        if not {"env", "episodes", "success"} <= set(report["random_floor"]):
            raise SystemExit(f"--floor {floor}: not the JSON of `reference_ppo.py random` (env, episodes, success)")
    for arm, seeds in curves.items():
        matrix = np.array([[np.nan if v is None else v for v in c] for c in seeds.values()], dtype=float)
        per_bin = [iqm_ci(col[~np.isnan(col)]) if (~np.isnan(col)).any() else None for col in matrix.T]
        report["arms"][arm] = {
            "seeds": list(seeds),
            "iqm_ci": per_bin,
            "last_bin_per_seed": [None if np.isnan(v) else float(v) for v in matrix[:, -1]],
            **({"settings": settings[arm]} if arm in settings else {}),
        }
    if (root / "sb3").is_dir():
        first = next((root / "sb3").glob("seed*/run.json"), None)
        if first is not None:
            report["sb3_settings"] = json.loads(first.read_text())
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(report, indent=2))
    _plot(report, out_json.with_suffix(".png"))
    return report


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("sb3", "ours"):
        r = sub.add_parser(name)
        r.add_argument("--env", required=True)
        r.add_argument("--frames", type=int, required=True)
        r.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
        r.add_argument("--out", type=Path, default=ROOT / "runs" / "reference_ppo")
        r.add_argument(
            "--export", type=Path, default=None, help="copy finished runs' curves here; skip seeds found there"
        )
        r.add_argument("extra", nargs="*", help="ours: recipe overrides (key=value)")
    rnd = sub.add_parser("random")
    rnd.add_argument("--env", required=True)
    rnd.add_argument("--episodes", type=int, default=200)
    c = sub.add_parser("compare")
    c.add_argument("--env", required=True)
    c.add_argument("--root", type=Path, required=True)
    c.add_argument("--bin", type=int, default=20_000)
    c.add_argument("--json", type=Path, required=True)
    c.add_argument(
        "--ours",
        nargs="+",
        metavar="LABEL=DIR",
        help="our arms, each a folder of seed* runs (default: ROOT/ours, labelled ours)",
    )
    c.add_argument("--floor", type=Path, default=None, help="the JSON of `reference_ppo.py random`: drawn and recorded")
    args = p.parse_args(argv)
    if args.cmd == "random":
        print(
            json.dumps({"env": args.env, "episodes": args.episodes, "success": random_success(args.env, args.episodes)})
        )
        return
    if args.cmd == "compare":
        ours = None
        if args.ours:
            bad = [a for a in args.ours if "=" not in a]
            if bad:
                raise SystemExit(f"--ours takes LABEL=DIR, got {', '.join(bad)}")
            ours = {label: Path(folder) for label, folder in (a.split("=", 1) for a in args.ours)}
        report = compare(args.env, args.root, args.bin, args.json, ours=ours, floor=args.floor)
        print(json.dumps(report["arms"], indent=1))
        return
    if args.cmd == "sb3" and args.extra:
        raise SystemExit(f"sb3 runs with its documented defaults and takes no overrides, got {' '.join(args.extra)}")
    for seed in args.seeds:
        status = run_cell(args.cmd, args.env, args.frames, seed, args.out, args.export, args.extra)
        print(json.dumps({f"{args.cmd}/{args.env}/seed{seed}": status}))


if __name__ == "__main__":
    main()
