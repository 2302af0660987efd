"""Exploration benchmark: a uniform-random policy, PPO, PPO + RND and Adventurer
(without the resettable premise, with it at every reset, and with it at half
the resets), several seeds, IQM with bootstrap confidence intervals.

Every arm gets the same treatment: one intrinsic-reward normaliser for all
(``--intrinsic-norm``, RND's by default), the same estimator schedule, the same
sign-clipped Atari rewards, beta and budget; the arms differ only in the
estimator (and the policy for ``random``).

    python benchmarks/exploration.py run eval_every=0 --env montezuma --frames 262144 --seeds 0 1 2
    python benchmarks/exploration.py run --env fetch_pick_and_place --frames 100000 --seeds 0 1 2
    python benchmarks/exploration.py aggregate --env montezuma --out results/exploration/montezuma.json
    python benchmarks/exploration.py aggregate --env montezuma --at-frames 131072 ...  # at a common budget
    python benchmarks/exploration.py run --quick ...                       # 2,048 frames a run
    python benchmarks/exploration.py run --env multiroom --tag multiroom_procedural layout_seed=none ...  \
# the procedural layout

Frames are agent steps (Atari: 4 emulator frames each, frameskip 4).

Each (env, method, seed) is one run folder under --root; ``run`` skips finished
runs and resumes unfinished ones from their checkpoint. A finished run is
exported at once to ``--export`` (``results/exploration/runs``, committed): its
config and the CSVs of the metrics that ``aggregate`` and the curves read, a
few hundred kB, not its checkpoint. ``run`` also skips runs found finished
there, so a grid can be spread over machines whose ``runs/`` is not kept.
``aggregate`` reads every run's CSV metrics under ``--root``; point it at the
export folder to aggregate a grid run in several sessions:

    python benchmarks/exploration.py aggregate --env multiroom --root results/exploration/runs \
--out results/exploration/minigrid_multiroom.json

It records each method's settings (every config key but those that make the
arm and those that say where a run ran) and names, under its table, any the
methods do not share: a grid compares like with like only at one batch size,
schedule and budget.

``evaluate`` plays each finished run's final policy (sampled, as in training)
from the env's own starts, ``--episodes-per-env`` episodes in each of
``--eval-envs`` envs, and logs ``eval/start_success`` and
``eval/start_episode_length`` into the run (and its exported copy), where
``aggregate`` reads them. Training success is not comparable across arms
once the resettable premise starts episodes from the memory's states; this
is:

    python benchmarks/exploration.py evaluate --env multiroom --root runs/grid --frames 1000000

``windows`` gives one metric of each run as the mean of its logged batches in each ``--window``-frame
window, the figures the results pages quote window by window (what share of episodes moved the
object in each 20k steps, say):

    python benchmarks/exploration.py windows --env fetch_pick_and_place --root results/exploration/runs \
--methods ppo adventurer --seeds 0 --metric train/object_moved_rate --window 20000

``export`` copies the finished runs under ``--root`` to ``--export`` again (what :func:`export_run`
keeps grew since they were exported, say):

    python benchmarks/exploration.py export --env fetch_pick_and_place --root runs/grid_robotics --frames 1000000

``memory`` reads a resettable Montezuma run's checkpoint and says where its premise's memory stood: the rooms of
the states kept for the next epoch, and how many hold a key:

    python benchmarks/exploration.py memory --env montezuma --root runs/grid --methods adventurer_reset --seeds 0
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

#: Appendix A's premise until the memory's episodes have learned the goal, then the start's success rate: the
#: arms built on it add one key each
GOAL_LEARNED = ("novelty=bigan", "resettable=true", "memory_probability=auto", "memory_share_rule=goal_learned")
#: Go-Explore's split: half the resets from memory, those episodes played at random, PPO trained on the others,
#: its intrinsic return bootstrapped at their ends (they do not run on into a random episode)
EXPLORE_SPLIT = (
    "novelty=bigan",
    "resettable=true",
    "memory_probability=0.5",
    "memory_policy=random",
    "episodic_intrinsic=bootstrap",
)

METHODS = {
    "random": ["policy=random", "novelty=none"],
    # the premise's control: a uniform-random policy started from the BiGAN's most novel states, which it trains
    # only to rank them (what the premise buys without a learned policy)
    "random_reset": ["policy=random", "novelty=bigan", "resettable=true"],
    # ... with RND ranking the memory instead of the BiGAN: the two estimators compared in the premise alone
    "random_reset_rnd": ["policy=random", "novelty=rnd", "resettable=true"],
    # ... and the memory's states drawn uniformly from the epoch's instead (the estimator's ranking left out)
    "random_reset_uniform": ["policy=random", "novelty=bigan", "resettable=true", "memory_ranking=uniform"],
    "ppo": ["novelty=none"],
    "ppo_rnd": ["novelty=rnd"],
    "adventurer": ["novelty=bigan"],
    "adventurer_reset": ["novelty=bigan", "resettable=true"],
    # RND under the same premise, RND ranking the memory: the paper's HandManipulateBlock claim compares the two
    # estimators "for both resettable and non-resettable conditions"
    "ppo_rnd_reset": ["novelty=rnd", "resettable=true"],
    # Appendix A restores a memory state at every reset; on MiniGrid's fixed layout that arm never trains from
    # the env's own start (README). Half the resets from memory keeps half the episodes starting there.
    "adventurer_reset_half": ["novelty=bigan", "resettable=true", "memory_probability=0.5"],
    # E3B's episodic bonus on each estimator's embedding, times its global novelty (Henaff et al. 2023)
    "rnd_episodic": ["novelty=rnd", "episodic=product"],
    "adventurer_episodic": ["novelty=bigan", "episodic=product"],
    # the same, the episodic bonus measuring states in E3B's inverse-dynamics embedding instead of E(s)
    "adventurer_e3b": ["novelty=bigan", "episodic=product", "episodic_embedding=inverse_dynamics"],
    # the share of resets from memory adapts to how often fresh starts still reach new states
    "adventurer_reset_auto": [
        "novelty=bigan",
        "resettable=true",
        "memory_probability=auto",
        "memory_share_rule=new_states",
    ],
    # ... or to how far episodes from the env's start lag those from the memory in success
    "adventurer_reset_success": [
        "novelty=bigan",
        "resettable=true",
        "memory_probability=auto",
        "memory_share_rule=success_gap",
    ],
    # ... or, once anything succeeded, to the start's own success rate
    "adventurer_reset_start": [
        "novelty=bigan",
        "resettable=true",
        "memory_probability=auto",
        "memory_share_rule=start_success",
    ],
    # ... or Appendix A's premise until the memory's episodes have learned the goal, then the start's success rate
    "adventurer_reset_learned": [*GOAL_LEARNED],
    # the two robust parts together: E3B's episodic bonus on E(s) (the procedural grids' best arm) under the
    # goal_learned share of resets from memory (Appendix A's premise until the memory's episodes reach the goal)
    "adventurer_episodic_reset_learned": [*GOAL_LEARNED, "episodic=product"],
    # goal_learned with five times the entropy bonus (0.05): on Montezuma a random policy from the premise's states
    # covers more than PPO's (random_reset), so this keeps PPO's policy nearer to uniform where it has nothing to
    # exploit; does it keep MiniGrid's solution from the start?
    "adventurer_reset_learned_entropy": [*GOAL_LEARNED, "entropy_coef=0.05"],
    # goal_learned with the intrinsic return stopped at episode ends: under the premise an episode's end restores a
    # state of the memory, the most novel of the last epoch, so a non-episodic intrinsic return (RND's, the default)
    # pays the agent to end its episodes
    "adventurer_reset_learned_int_episodic": [*GOAL_LEARNED, "episodic_intrinsic=true"],
    # ... stopped and valued at the last state instead (every end a truncation): a stopped return charges the agent
    # for every end, the goal's too (on the fixed layout the pilot above stopped reaching it from the memory)
    "adventurer_reset_learned_int_bootstrap": [*GOAL_LEARNED, "episodic_intrinsic=bootstrap"],
    # Go-Explore's split (the premise's memory played by a random policy covers more than by PPO: random_reset)
    "adventurer_reset_explore": [*EXPLORE_SPLIT],
    # ... and only the memory's own episodes feed the memory: below a share of 1 the states near the env's start grow
    # rare and may score as novel, so the episodes from the start could pull the memory back there
    "adventurer_reset_explore_memory": [*EXPLORE_SPLIT, "memory_admission=memory"],
    # one estimator of the BiGAN and RND, their standardised scores averaged
    "ensemble": ["novelty=bigan+rnd"],
    # ... over their running std without centring: non-negative, where the z-scores pay most steps a negative reward
    "ensemble_scale": ["novelty=bigan+rnd", 'novelty_kwargs={"standardize":"scale"}'],
    # the paper's method as written: Eq. 5's normaliser (every other arm takes --intrinsic-norm, RND's)
    "adventurer_eq5": ["novelty=bigan", "intrinsic_norm=eq5"],
    # ... with beta scaled by the ratio of the two normalisers' per-step intrinsic std on the fixed layout (0.58-0.71
    # against 0.006-0.010 after 200k frames: about 1/75), so that Eq. 5's reward weighs what RND's does: is it the
    # scale that loses, or the centring?
    "adventurer_eq5_small_beta": ["novelty=bigan", "intrinsic_norm=eq5", "beta=0.004"],
}
#: config keys that make the arms what they are, or only say where and how a run ran: every other key is
#: a setting the arms of one grid must share (``settings`` in the aggregate; a difference is reported)
ARM_KEYS = frozenset(
    {
        "policy",
        "novelty",
        "novelty_kwargs",
        "alpha",
        "resettable",
        "memory_size",
        "memory_weighting",
        "memory_ranking",
        "memory_probability",
        "memory_share_rule",
        "memory_policy",
        "memory_admission",
        "episodic",
        "episodic_ridge",
        "episodic_embedding",
        "intrinsic_norm",
        "beta",
        "entropy_coef",
        "episodic_intrinsic",
    }
)
RUN_KEYS = frozenset(
    {
        "seed",
        "output_dir",
        "logger",
        "progress",
        "pictures",
        "checkpoint_every",
        "resume",
        "device",
        "ray_address",
        "mp_start_method",
    }
)
#: what configs written before commit 5d0cb98 (optional keys became ``None``) hold for ``None``
LEGACY_NONE = {"max_episode_steps": 0, "intrinsic_norm_decay": 0.0}
#: keys added with the behaviour of the runs before them as a value: a config without the key ran with it
ADDED_AS = {"policy_obs_norm": False, "minigrid_obs": "pixels", "policy_scale": "state"}


def final_metrics(env: str) -> tuple[str, ...]:
    from torchrl_adventurer.metrics import exploration_metrics

    return exploration_metrics(env)


def run_dir(root: Path, env: str, method: str, seed: int) -> Path:
    return root / env / method / f"seed{seed}"


def arm_args(method: str, intrinsic_norm: str) -> list[str]:
    """The recipe overrides of one arm; every arm with an estimator gets the same normaliser."""
    args = list(METHODS[method])
    if "novelty=none" not in args and not any(a.startswith("intrinsic_norm=") for a in args):
        args.append(f"intrinsic_norm={intrinsic_norm}")
    return args


def exported_metrics(env: str) -> tuple[str, ...]:
    """What :func:`export_run` keeps of a run: what ``aggregate`` and its curves read."""
    from torchrl_adventurer.metrics import DIAGNOSTICS

    # the resettable arms' share of episodes and of steps from the memory: what an adaptive share reacted to; the
    # episodes ended per batch: their mean length (steps over episodes), which tells a policy that ends its episodes;
    # Fetch's gripper cells: where the arm went, whether or not it met the object
    return (
        *final_metrics(env),
        *DIAGNOSTICS,
        "time/sps",
        "train/episodes",
        "train/episodes_from_memory",
        "train/frames_from_memory",
        "train/gripper_cells",
    )


def export_run(run: Path, dest: Path, env: str) -> Path:
    """Copy a finished run's config and metric CSVs (not its checkpoint) to ``dest``."""
    import shutil

    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(run / "config.json", dest / "config.json")
    if (run / "run_info.json").is_file():
        shutil.copy2(run / "run_info.json", dest / "run_info.json")
    for metric in exported_metrics(env):
        src = run / "csv" / "scalars" / f"{metric}.csv"
        if src.is_file():
            (dest / "csv" / "scalars" / metric).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / "csv" / "scalars" / f"{metric}.csv")
    return dest


def checkpoint_frames(saved: dict) -> int:
    """The frames a loaded checkpoint was written at (top level: before the Checkpointer)."""
    return int(saved["counters"]["frames"] if "counters" in saved else saved["frames"])


def run_one(
    root: Path,
    env: str,
    method: str,
    seed: int,
    frames: int,
    extra: list[str],
    intrinsic_norm: str = "rnd",
    export: Path | None = None,
    folder: str | None = None,
) -> str:
    """Run (or resume) one grid cell; ``"exported"`` if ``export`` holds it finished already."""
    from torchrl_adventurer.checkpoint import load_checkpoint

    out = run_dir(root, folder or env, method, seed)
    done_at = None if export is None else run_dir(export, folder or env, method, seed)
    if done_at is not None and _frames_done(done_at) >= frames:
        return "exported"
    ckpt = out / "checkpoint.pt"
    args = [
        f"env={env}",
        f"seed={seed}",
        f"total_frames={frames}",
        f"output_dir={out}",
        "progress=false",
        *arm_args(method, intrinsic_norm),
        *extra,
    ]
    if ckpt.is_file():
        done = checkpoint_frames(load_checkpoint(ckpt))
        if done >= frames:
            if done_at is not None:
                export_run(out, done_at, env)
            return "done"
        args.append(f"resume={ckpt}")
    subprocess.run([sys.executable, str(ROOT / "recipes" / "ppo_adventurer.py"), *args], check=True, cwd=ROOT)
    if done_at is not None:
        export_run(out, done_at, env)
    return "ran"


#: what ``evaluate`` logs: the final policy from the env's own starts
START_EVAL = ("eval/start_success", "eval/start_episode_length")
SUCCESS = "train/success_rate"


def first_episodes(done: torch.Tensor, success: torch.Tensor, per_env: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Success and length of the first ``per_env`` episodes of each env.

    ``done`` and ``success`` are ``[num_envs, steps]`` (the ``next`` done flag
    and ``is_success``, the collector's env-major batch order). Taking each env's
    first episodes, not all those that ended, keeps short (successful)
    episodes from being counted more often than long ones. Returns two
    ``[num_envs, per_env]`` tensors."""
    done, success = done.bool(), success.bool()
    out_s, out_len = [], []
    for d, s in zip(done, success):
        ends = d.nonzero().flatten()[:per_env]
        if len(ends) < per_env:
            raise ValueError(f"an env ended {len(ends)} episodes, fewer than the {per_env} asked for: roll out longer")
        starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
        out_s.append(s[ends])
        out_len.append(ends - starts + 1)
    return torch.stack(out_s), torch.stack(out_len)


def evaluate_from_start(
    run: Path,
    *,
    episodes_per_env: int = 8,
    num_envs: int = 16,
    seed: int = 20_000,
    max_frames: int = 2_000_000,
    saved: dict | None = None,
) -> dict:
    """The final policy of ``run`` (its checkpoint, or ``saved`` when already
    loaded), sampled as in training, over ``episodes_per_env`` episodes in each
    of ``num_envs`` envs that start where the env starts (no resettable
    memory); the random arm plays uniformly."""
    from torchrl.collectors import Collector

    from torchrl_adventurer.checkpoint import load_checkpoint
    from torchrl_adventurer.envs.factory import make_env, task_spec
    from torchrl_adventurer.models import make_models

    cfg = json.loads((run / "config.json").read_text())
    kwargs = dict(
        sticky_prob=cfg.get("sticky_prob", 0.25),
        layout_seed=cfg.get("layout_seed", 1),
        max_episode_steps=cfg.get("max_episode_steps") or None,
        minigrid_obs=cfg.get("minigrid_obs", ADDED_AS["minigrid_obs"]),
    )
    env = make_env(cfg["env"], num_envs=num_envs, seed=seed + int(cfg.get("seed", 0)), vector=True, **kwargs)
    policy = None
    if cfg.get("policy", "ppo") != "random":
        task = task_spec(cfg["env"], minigrid_obs=kwargs["minigrid_obs"])
        policy = make_models(  # as the run built it: its config records the resolved settings (ADDED_AS: older runs)
            env.observation_spec,
            env.action_spec,
            image_key=task.obs_key if task.image else None,
            obs_norm=cfg.get("policy_obs_norm", ADDED_AS["policy_obs_norm"]),
            policy_scale=cfg.get("policy_scale", ADDED_AS["policy_scale"]),
        ).actor
        saved = load_checkpoint(run / "checkpoint.pt") if saved is None else saved
        policy.load_state_dict(saved.get("parts", saved)["actor"])  # (top level: before the Checkpointer)
    torch.manual_seed(seed + int(cfg.get("seed", 0)))
    per_batch = num_envs * 128
    collector = Collector(
        env,
        policy,
        frames_per_batch=per_batch,
        total_frames=-(-max_frames // per_batch) * per_batch,
        auto_register_policy_transforms=False,
    )
    done, success = [], []
    try:
        for batch in collector:  # [num_envs, 128]
            done.append(batch["next", "done"].squeeze(-1))
            success.append(
                batch["next", "is_success"].squeeze(-1)
                if ("next", "is_success") in batch.keys(True)
                else torch.zeros_like(done[-1])
            )
            if (torch.cat(done, 1).sum(1) >= episodes_per_env).all():
                break
        else:
            raise ValueError(f"{run}: not every env ended {episodes_per_env} episodes in {max_frames} frames")
    finally:
        collector.shutdown()
    s, length = first_episodes(torch.cat(done, 1), torch.cat(success, 1), episodes_per_env)
    return {
        "eval/start_success": float(s.float().mean()),
        "eval/start_episode_length": float(length.float().mean()),
        "episodes": int(s.numel()),
    }


def log_start_eval(run: Path, result: dict, frames: int) -> None:
    """Write :func:`evaluate_from_start`'s result as one CSV row at ``frames``
    (where ``aggregate`` and ``read_scalar`` read it)."""
    for metric in START_EVAL:
        f = run / "csv" / "scalars" / f"{metric}.csv"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(f"{frames},{result[metric]}\n")


def memory_rooms(run: Path) -> dict:
    """Where a Montezuma run's premise memory stood at its last checkpoint: the rooms of the states kept
    for the next epoch (RAM byte 3, room 1 the start's) and how many of them hold a key."""
    from collections import Counter

    from torchrl_adventurer.checkpoint import load_checkpoint
    from torchrl_adventurer.envs.atari import MONTEZUMA_KEY_BITS
    from torchrl_adventurer.envs.factory import make_single_env
    from torchrl_adventurer.envs.snapshot import decode_state, restore

    config = json.loads((run / "config.json").read_text())
    if config.get("env") != "montezuma" or not config.get("resettable"):
        raise ValueError(f"{run} is not a resettable Montezuma run: its memory's rooms are Montezuma's RAM")
    kept = load_checkpoint(run / "checkpoint.pt")["parts"]["memory"]["previous"]
    env = make_single_env("montezuma", seed=0)
    rooms, with_key = Counter(), 0
    for _, state in kept:
        room, _, _, inventory = restore(env, decode_state(torch.as_tensor(state))).get("ram_cell").tolist()
        rooms[int(room)] += 1
        with_key += bool(inventory & MONTEZUMA_KEY_BITS)
    env.close()
    return {"states": len(kept), "rooms": dict(sorted(rooms.items())), "with_key": with_key}


def evaluate_runs(root: Path, export: Path | None, folder: str, methods: list[str], frames: int, **kw) -> dict:
    """:func:`evaluate_from_start` on every run under ``root/folder`` whose
    checkpoint has ``frames`` frames or more, logged into the run and, where
    it was exported, into its copy under ``export``."""
    from torchrl_adventurer.checkpoint import load_checkpoint

    out = {}
    for method in methods:
        for run in sorted((root / folder / method).glob("seed*")):
            if not (run / "checkpoint.pt").is_file():
                continue
            saved = load_checkpoint(run / "checkpoint.pt")
            done = checkpoint_frames(saved)
            if done < frames:
                continue
            result = evaluate_from_start(run, saved=saved, **kw)
            for dest in (run, None if export is None else export / folder / method / run.name):
                if dest is not None and dest.is_dir():
                    log_start_eval(dest, result, done)
            out[f"{method}/{run.name}"] = result
            print(f"{method}/{run.name}: {json.dumps(result)}", flush=True)
    return out


def _final(run: Path, metric: str, at: int | None = None) -> float | None:
    from torchrl_adventurer.plotting import read_scalar

    rows = read_scalar(run, metric, at)
    if not len(rows):
        return None
    tail = rows[-10:, 1] if metric.endswith(("episode_return", "success_rate", "success", "_rate")) else rows[-1:, 1]
    return float(tail.mean())


def _first_above(run: Path, metric: str, level: float, at: int | None = None) -> int | None:
    """The first logged frame at which ``metric`` exceeds ``level`` (None: never), which
    says when an arm found the solution, where the final value says only whether it kept it."""
    from torchrl_adventurer.plotting import read_scalar

    rows = read_scalar(run, metric, at)
    above = rows[rows[:, 1] > level, 0]
    return int(above[0]) if len(above) else None


def _frames_done(run: Path) -> int:
    from torchrl_adventurer.plotting import read_scalar

    rows = read_scalar(run, "time/sps")
    return int(rows[-1, 0]) if len(rows) else 0


def _finished(run: Path, frames: int) -> bool:
    """Whether ``run`` logged ``frames`` frames and the whole budget of its own config (``total_frames``)."""
    cfg = run / "config.json"
    budget = json.loads(cfg.read_text()).get("total_frames", 0) if cfg.is_file() else None
    return budget is not None and _frames_done(run) >= max(frames, budget)


def metric_windows(root: Path, env: str, methods: list[str], seeds: list[int], metric: str, window: int) -> dict:
    """``metric`` of each run of ``methods`` x ``seeds`` under ``root / env`` as the mean of its logged
    batches in each ``window``-frame window (:func:`torchrl_adventurer.plotting.window_means`, keyed by
    ``method/seedN``); a run that never logged the metric is named, not skipped."""
    from torchrl_adventurer.plotting import read_scalar, window_means

    runs = {f"{m}/seed{s}": run_dir(root, env, m, s) for m in methods for s in seeds}
    missing = [name for name, run in runs.items() if not run.is_dir()]
    if missing:
        raise SystemExit(
            f"no run folder for {', '.join(missing)} under {root / env}: finished runs are exported under "
            "results/exploration/runs, so pass that as --root (or the lanes' root for running ones)"
        )
    out = {}
    for name, run in runs.items():
        rows = read_scalar(run, metric)
        if not len(rows):
            raise SystemExit(f"{name} ({run}) never logged {metric!r}; its metrics are the CSVs under {run / 'csv'}")
        out[name] = window_means(rows.tolist(), window, int(rows[-1, 0]))
    return {"env": env, "metric": metric, "window": window, "runs": out}


def _runs_at(root: Path, env: str, method: str, at: int | None) -> tuple[dict[Path, int], list[str]]:
    """The method's runs that reached ``at`` frames (all of them without ``at``),
    each with its frame count, and the names of those that did not."""
    done = {r: _frames_done(r) for r in sorted((root / env / method).glob("seed*"))}
    incomplete = [r.name for r, n in done.items() if at is not None and n < at]
    return {r: n for r, n in done.items() if r.name not in incomplete}, incomplete


def shared_settings(runs: list[Path]) -> dict:
    """The settings (config keys outside :data:`ARM_KEYS` and :data:`RUN_KEYS`) of one
    method's runs: each key's value, or ``{"per_seed": [...]}`` where the seeds differ. Keys
    of the novelty group (estimator schedule, intrinsic-reward normaliser) are an
    estimator arm's only: PPO and random play never read them. A key a run's config
    does not hold (it ran before the key existed) is recorded as :data:`ABSENT` for that
    run, so that a setting added since never reads as shared, unless the key came with
    the earlier runs' behaviour as a value (:data:`ADDED_AS`); renamed keys are left out.
    ``code_version`` is the commit each run started from."""
    from torchrl_adventurer.config import GROUPS, RENAMED

    configs = [json.loads((r / "config.json").read_text()) for r in runs if (r / "config.json").is_file()]
    configs = [{k: None if k in LEGACY_NONE and v == LEGACY_NONE[k] else v for k, v in c.items()} for c in configs]
    estimator = any(c.get("novelty", "none") != "none" for c in configs)
    skip = ARM_KEYS | RUN_KEYS | set(RENAMED) | (set() if estimator else set(GROUPS["novelty"]))
    out = {}
    for key in sorted({k for c in configs for k in c} - skip):
        values = [c.get(key, ADDED_AS.get(key, ABSENT)) for c in configs]  # a run whose config lacks it ran before it
        out[key] = values[0] if all(v == values[0] for v in values) else {"per_seed": values}
    versions = [_code_version(r) for r in runs if (r / "config.json").is_file()]
    if versions:
        out["code_version"] = versions[0] if all(v == versions[0] for v in versions) else {"per_seed": versions}
    return out


#: what :func:`shared_settings` records for a key a run's config does not hold
ABSENT = "<absent>"


def _code_version(run: Path) -> str:
    """The commit a run started from (``run_info.json``; the first start of a resumed run), or
    ``"<unrecorded>"`` for runs made before runs recorded it."""
    info = run / "run_info.json"
    if not info.is_file():
        return "<unrecorded>"
    starts = json.loads(info.read_text()).get("starts", [])
    commits = sorted({s.get("git_commit") or "?" for s in starts})
    return "+".join(commits) if commits else "<unrecorded>"


def mismatched_settings(res: dict) -> dict[str, dict[str, object]]:
    """``{key: {method: value}}`` for each setting the methods of an aggregate do not
    share, or on which one method's seeds differ: e.g. one arm run with
    8 envs x 128 steps beside others with 16, which would give it twice the updates per
    frame. Keys only some methods have (the estimator arms' novelty settings) are
    compared among those."""
    out = {}
    for key in sorted({k for r in res.values() for k in r.get("settings", {})}):
        values = {m: r["settings"][key] for m, r in res.items() if key in r.get("settings", {})}
        first = next(iter(values.values()))
        if any(v != first or isinstance(v, dict) and "per_seed" in v for v in values.values()):
            out[key] = values
    return out


def _iqm_ci(values) -> dict:
    from torchrl.collectors import bootstrap_estimate

    est = bootstrap_estimate(
        torch.tensor(values, dtype=torch.float64), statistic="iqm", generator=torch.Generator().manual_seed(0)
    )
    return {"iqm": float(est["estimate"]), "ci_low": float(est["ci_low"]), "ci_high": float(est["ci_high"])}


def frames_to_success(runs: dict[Path, int], level: float, at: int | None = None) -> dict:
    """The first frame at which each run's training success exceeds ``level``, and their IQM [95 % CI]
    over seeds with "never" counted as the run's budget (a lower bound: the IQM cannot hide a seed that
    never got there)."""
    first = [_first_above(r, SUCCESS, level, at) for r in runs]
    counted = [n if f is None else f for f, n in zip(first, runs.values())]
    return {
        "level": level,
        "per_seed": first,
        "never": sum(f is None for f in first),
        "frames": _iqm_ci(counted) if counted else None,
    }


def aggregate(
    root: Path,
    env: str,
    at: int | None = None,
    folder: str | None = None,
    *,
    success_level: float | None = None,
    methods: list[str] | None = None,
) -> dict:
    """IQM and 95 % bootstrap CI over seeds of each method's final metrics (of
    ``methods``, default every one with runs); with
    ``at``, read every run as it stood at ``at`` frames and leave out the runs
    that have not got that far (listed under "incomplete"). ``success_level``
    adds :func:`frames_to_success` at that level (``first_success_above``)."""

    res: dict = {}
    for method in methods or METHODS:
        runs, incomplete = _runs_at(root, folder or env, method, at)
        if not runs and not incomplete:
            continue
        res[method] = {"seeds": len(runs), "frames": min(runs.values(), default=0) if at is None else at}
        if incomplete:
            res[method]["incomplete"] = incomplete
        for metric in (*final_metrics(env), *START_EVAL):
            vals = [v for v in (_final(r, metric, at) for r in runs) if v is not None]
            if not vals:
                continue
            res[method][metric] = {**_iqm_ci(vals), "per_seed": vals}
        if SUCCESS in final_metrics(env):
            res[method]["first_success_above_half"] = [_first_above(r, SUCCESS, 0.5, at) for r in runs]
            if success_level is not None and runs:
                res[method]["first_success_above"] = frames_to_success(runs, success_level, at)
        if runs:
            res[method]["settings"] = shared_settings(list(runs))
    return res


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=["run", "aggregate", "evaluate", "memory", "windows", "export"])
    p.add_argument("--env", default="montezuma")
    p.add_argument(
        "--methods",
        nargs="+",
        default=list(METHODS),
        choices=list(METHODS),
        help="the arms to run, evaluate or aggregate (default: all; aggregate: the table and curves of these alone)",
    )
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--frames", type=int, default=500_000)
    p.add_argument("--root", default="runs/exploration")
    p.add_argument(
        "--export",
        default=str(ROOT / "results" / "exploration" / "runs"),
        help="run: copy finished runs' metrics here ('' for none)",
    )
    p.add_argument("--out", default=None, help="aggregate: JSON path (a PNG of curves is written beside it)")
    p.add_argument(
        "--at-frames", type=int, default=None, help="aggregate: read the runs as they stood at this many frames"
    )
    p.add_argument("--quick", action="store_true", help="2,048 frames, small rollouts, one estimator epoch a batch")
    p.add_argument(
        "--tag",
        default=None,
        help="the runs' folder under --root / --export instead of the env's name "
        "(e.g. multiroom_procedural for layout_seed=none, so its runs stay apart from the fixed layout's)",
    )
    p.add_argument(
        "--intrinsic-norm",
        default="rnd",
        choices=["rnd", "eq5"],
        help="the one intrinsic-reward normaliser of every arm with an estimator",
    )
    p.add_argument(
        "--success-level",
        type=float,
        default=None,
        help="aggregate: also the frames each run needs to pass this training success (e.g. 0.4 on Fetch)",
    )
    p.add_argument("--metric", default=None, help="windows: the logged metric, e.g. train/object_moved_rate")
    p.add_argument("--window", type=int, default=20_000, help="windows: frames a window")
    p.add_argument("--episodes-per-env", type=int, default=8, help="evaluate: episodes in each env")
    p.add_argument("--eval-envs", type=int, default=16, help="evaluate: envs")
    p.add_argument("extra", nargs="*", help="more recipe key=value overrides")
    args = p.parse_intermixed_args(argv)  # recipe overrides may come before or after the options
    if args.at_frames is not None and args.at_frames <= 0:
        p.error(f"--at-frames must be a positive number of frames, got {args.at_frames}")
    for flag, value in (("--episodes-per-env", args.episodes_per_env), ("--eval-envs", args.eval_envs)):
        if value <= 0:
            p.error(f"{flag} must be positive, got {value}")
    root = Path(args.root)
    extra = list(args.extra)
    if args.quick:
        args.frames = 2048
        extra += ["num_envs=4", "rollout_steps=64", "eval_every=0", "obs_norm_warmup=64", "novelty_epochs=1"]
    if args.command == "run":
        export = Path(args.export) if args.export and not args.quick else None  # --quick runs are smoke runs: not kept
        status = {
            f"{m}/seed{s}": run_one(root, args.env, m, s, args.frames, extra, args.intrinsic_norm, export, args.tag)
            for m in args.methods
            for s in args.seeds
        }
        print(json.dumps(status))
        return status
    if args.command == "export":  # finished runs only: a running one is exported by its lane when it ends
        if not args.export:
            p.error("export needs --export, the folder the finished runs are copied to")
        folder = args.tag or args.env
        copied = {
            f"{m}/{r.name}": str(export_run(r, Path(args.export) / folder / m / r.name, args.env))
            for m in args.methods
            for r in sorted((root / folder / m).glob("seed*"))
            if _finished(r, args.frames)
        }
        print(json.dumps(copied, indent=2))
        return copied
    if args.command == "windows":
        if not args.metric:
            p.error("windows needs --metric, e.g. --metric train/object_moved_rate")
        if args.window <= 0:
            p.error(f"--window must be a positive number of frames, got {args.window}")
        res = metric_windows(root, args.tag or args.env, args.methods, args.seeds, args.metric, args.window)
        for name, means in res["runs"].items():
            cells = "  ".join(
                f"{i * args.window // 1000}k {'-' if v is None else f'{v:.3f}'}" for i, v in enumerate(means)
            )
            print(f"{name}: {cells}")
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(res, indent=2))
        return res
    if args.command == "memory":  # where each resettable run's memory stood at its last checkpoint
        runs = {f"{m}/seed{s}": run_dir(root, args.tag or args.env, m, s) for m in args.methods for s in args.seeds}
        where = {name: memory_rooms(run) for name, run in runs.items() if (run / "checkpoint.pt").is_file()}
        print(json.dumps(where, indent=2))
        return where
    if args.command == "evaluate":
        return evaluate_runs(
            root,
            Path(args.export) if args.export else None,
            args.tag or args.env,
            args.methods,
            args.frames,
            episodes_per_env=args.episodes_per_env,
            num_envs=args.eval_envs,
        )
    res = aggregate(root, args.env, args.at_frames, args.tag, success_level=args.success_level, methods=args.methods)
    out = Path(args.out or root / f"{args.env}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    from torchrl_adventurer.metrics import DIAGNOSTICS
    from torchrl_adventurer.plotting import plot_runs, read_scalar

    runs = [r for m in args.methods for r in _runs_at(root, args.tag or args.env, m, args.at_frames)[0]]
    shown = [
        m for m in (*final_metrics(args.env), *DIAGNOSTICS) if any(len(read_scalar(r, m, args.at_frames)) for r in runs)
    ]
    if shown:  # no empty panels (eval/success of runs with eval_every=0)
        plot_runs(runs, out.with_suffix(".png"), metrics=tuple(shown), max_frames=args.at_frames)
    print(markdown_table(res, args.env))
    if differ := mismatched_settings(res):
        print(
            "warning: the methods do not share these settings, so the table does not compare like with like: "
            f"{json.dumps(differ)}",
            file=sys.stderr,
        )
    return res


def markdown_table(res: dict, env: str) -> str:
    """The README's table of an aggregate: IQM [95 % CI] of each metric; with success,
    also the per-seed success values and the first frame at which each seed passed 0.5."""
    names = (*final_metrics(env), *(m for m in START_EVAL if any(m in r for r in res.values())))
    seeded = [m for m in (SUCCESS, START_EVAL[0]) if m in names]
    first = any("first_success_above_half" in r for r in res.values())
    level = next((r["first_success_above"]["level"] for r in res.values() if "first_success_above" in r), None)
    head = [
        *names,
        *(f"{m}, per seed" for m in seeded),
        *([f"first frame with {SUCCESS} > 0.5, per seed"] if first else []),
        *([f"frames to {SUCCESS} > {level} (never: the budget)"] if level is not None else []),
    ]
    lines = ["| method | seeds | " + " | ".join(head) + " |", "|---|---|" + "---|" * len(head)]
    for method, r in res.items():
        cells = [f"{r[m]['iqm']:.2f} [{r[m]['ci_low']:.2f}, {r[m]['ci_high']:.2f}]" if m in r else "-" for m in names]
        cells += [", ".join(f"{v:.2f}" for v in r[m]["per_seed"]) if m in r else "-" for m in seeded]
        if first:
            cells.append(
                ", ".join(
                    "never" if f is None else f"{round(f / 1000)}k" for f in r.get("first_success_above_half", [])
                )
                or "-"
            )
        if level is not None:
            block = r.get("first_success_above")
            f = block and block["frames"]
            cells.append(
                f"{f['iqm'] / 1000:.0f}k [{f['ci_low'] / 1000:.0f}k, {f['ci_high'] / 1000:.0f}k], "
                f"never in {block['never']} of {len(block['per_seed'])}"
                if f
                else "-"
            )
        lines.append(f"| {method} | {r['seeds']} | " + " | ".join(cells) + " |")
    if differ := mismatched_settings(res):
        lines.append("")
        lines.append(
            "Settings that differ between the methods: "
            + "; ".join(
                f"{key} ({', '.join(f'{m} {json.dumps(v)}' for m, v in values.items())})"
                for key, values in differ.items()
            )
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
