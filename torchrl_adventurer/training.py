"""Factories and helpers of the PPO recipe, importable by tests and users."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from .config import PPOConfig
from .envs.atari import MONTEZUMA_KEY_BITS
from .envs.factory import make_env, task_spec
from .envs.memory import NoveltyMemory, ResetToNovelState
from .envs.novelty import NoveltyTransform
from .novelty import make_estimator

__all__ = [
    "DIAGNOSTICS",
    "ExplorationMetrics",
    "Familiarity",
    "exploration_metrics",
    "evaluate",
    "make_novelty",
    "make_collector",
    "make_worker_env",
    "estimator_input",
    "warm_up_normalizer",
]

#: side of the square bins of Montezuma's (x, y) RAM position for ``train/binned_cells``
CELL_BIN = 8
#: side (metres) of the cubic bins of FetchPickAndPlace's object position
OBJECT_BIN = 0.02
#: displacement (metres) from its start above which an object counts as moved
OBJECT_MOVED = 0.02


def exploration_metrics(env: str) -> tuple[str, ...]:
    """The metrics that say how far a run explored on a task (the exploration
    benchmark aggregates them; the recipe draws them)."""
    family = task_spec(env).family
    if env == "montezuma":
        return ("train/binned_cells", "train/rooms_visited", "train/key_pickups", "train/doors_opened", "train/episode_return")
    if family == "robotics":
        return ("train/object_moved_rate", "train/object_cells", "train/success_rate", "eval/success")
    if family == "minigrid":
        return ("train/success_rate", "train/cells_visited", "train/rooms_visited", "train/episode_return")
    return ("train/episode_return",)


#: what the intrinsic stream did, drawn beside the exploration metrics
DIAGNOSTICS = ("train/entropy", "novelty/mean", "novelty/familiarity", "novelty/familiarity_drop", "novelty/intrinsic_reward_std")


def make_novelty(cfg: PPOConfig, env: EnvBase) -> NoveltyTransform | None:
    """The configured estimator wrapped in a :class:`NoveltyTransform` (``None`` for plain PPO).

    What it scores is the task spec's (Atari: the newest frame, RND's choice)."""
    if cfg.novelty == "none":
        return None
    spec = task_spec(cfg.env)
    obs_shape = tuple(env.observation_spec[spec.obs_key].shape)
    if spec.image:
        frames = spec.estimator_frames or obs_shape[-3]
        shape = (frames, *obs_shape[-2:])
    else:
        shape = obs_shape[-1:]
    kwargs = dict(cfg.extra)
    if cfg.novelty == "bigan":
        kwargs.setdefault("alpha", cfg.alpha)
    estimator = make_estimator(cfg.novelty, shape, **kwargs)
    return NoveltyTransform(estimator, in_keys=[spec.obs_key], last_frames=spec.estimator_frames)


def estimator_input(novelty: NoveltyTransform, batch: TensorDictBase) -> torch.Tensor:
    """The visited states of a batch, ``("next", obs)``, as the estimator reads them."""
    return novelty.input_of(batch.get(("next", novelty.in_keys[0])))


class Familiarity:
    """The per-batch familiarisation diagnostic: does the estimator learn the
    states it is trained on faster than it learns states like them?

    After an update, :meth:`trained` keeps the novelty of (up to ``n``) states
    the estimator has just trained on, scored with the updated weights. At the
    next batch, :meth:`heldout` takes the same number of that batch's states,
    scored by the same weights before anything trains on them, and returns
    ``novelty/familiarity``: the held-out mean minus the trained mean, in units
    of the held-out std. Positive: trained states are more familiar than fresh
    ones (the estimator has learnt them); about 0: it has not. With the drop of
    the trained states themselves (``NoveltyTrainer.update``'s
    ``familiarity_drop``) it shows how fast a visited region becomes familiar.
    """

    def __init__(self, n: int = 256):
        self.n = n
        self._trained: torch.Tensor | None = None

    def trained(self, scores: torch.Tensor) -> None:
        self._trained = scores.reshape(-1)[: self.n].detach().float()

    def heldout(self, scores: torch.Tensor) -> dict[str, float]:
        if self._trained is None:
            return {}
        fresh = scores.reshape(-1)
        fresh = fresh[torch.randperm(fresh.numel())[: self._trained.numel()]].float()
        gap = (fresh.mean() - self._trained.mean()) / fresh.std().clamp_min(1e-8)
        return {"novelty/familiarity": float(gap)}


@torch.no_grad()
def warm_up_normalizer(cfg: PPOConfig, novelty: NoveltyTransform) -> int:
    """Fill the estimator's input normaliser with ``cfg.obs_norm_warmup``
    uniform-random steps per env before anything is scored (RND's
    initialisation; CleanRL runs 50 x 128 random steps). Without it the first
    batch is scored on raw inputs, and Eq. 5's all-time statistics keep that
    batch's larger novelty for the whole run. The warm-up envs are seeded apart
    from the training envs and are not counted in ``total_frames``. Returns the
    number of states folded in (a multiple of one batch, at least the asked number)."""
    from torchrl.envs.utils import RandomPolicy

    if cfg.obs_norm_warmup == 0 or novelty.estimator.obs_norm is None:
        return 0
    env = make_env(cfg.env, num_envs=cfg.num_envs, seed=cfg.seed + 50_000, sticky_prob=cfg.sticky_prob, max_episode_steps=cfg.max_episode_steps or None, layout_seed=cfg.layout, vector=cfg.vector_env)
    per_batch = cfg.num_envs * min(cfg.rollout_steps, cfg.obs_norm_warmup)
    total = cfg.num_envs * cfg.obs_norm_warmup
    collector = Collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=per_batch, total_frames=total, auto_register_policy_transforms=False)
    done = 0
    for batch in collector:
        novelty.estimator.update_normalizer(novelty.input_of(batch.get(("next", novelty.in_keys[0]))))
        done += batch.numel()
    collector.shutdown()
    return done


def _copy(novelty: NoveltyTransform) -> NoveltyTransform:
    return NoveltyTransform(novelty.estimator, in_keys=novelty.in_keys, last_frames=novelty.last_frames)


def make_worker_env(cfg: PPOConfig, worker: int, num_envs: int, novelty: NoveltyTransform | None) -> EnvBase:
    """A worker's envs; with ``novelty`` the estimator scores inside the worker
    (one batch over the worker's envs per step).

    With ``cfg.resettable`` a ``ResetToNovelState`` follows the novelty, with a
    :class:`NoveltyMemory` whose epoch is the worker's share of one collector batch."""
    kwargs = dict(num_envs=num_envs, seed=cfg.seed + 1000 * worker, sticky_prob=cfg.sticky_prob, max_episode_steps=cfg.max_episode_steps or None, clip_reward=cfg.clip_reward, layout_seed=cfg.layout,
                  vector=cfg.vector_env, snapshots=cfg.resettable)
    env = make_env(cfg.env, **kwargs)
    if cfg.resettable:
        if novelty is None:
            raise ValueError("resettable=true needs a novelty estimator")
        memory = NoveltyMemory(cfg.memory_size, weighting=cfg.memory_weighting, epoch_length=num_envs * cfg.rollout_steps, seed=cfg.seed + worker)
        env.append_transform(Compose(_copy(novelty), ResetToNovelState(memory)))
    elif novelty is not None:
        env.append_transform(_copy(novelty))
    return env


def make_collector(cfg: PPOConfig, actor, novelty: NoveltyTransform | None, *, total_frames: int):
    """``single``: a ``Collector`` (novelty is scored on the collected batch by the
    recipe). ``multi``: a ``MultiSyncCollector`` whose workers score novelty in
    their envs with the estimator's weights in shared memory (workers are
    forked), so every in-place optimiser step is what the workers use for
    their next batch. The policy is feed-forward, so the collectors are told not
    to add TorchRL's recurrent-policy transforms (InitTracker, primers)."""
    if cfg.policy == "random":
        from torchrl.envs.utils import RandomPolicy

        env = make_worker_env(cfg, 0, cfg.num_envs, None)
        actor = RandomPolicy(env.full_action_spec)
    if cfg.collector == "single" or cfg.policy == "random":
        env = env if cfg.policy == "random" else make_worker_env(cfg, 0, cfg.num_envs, novelty if cfg.resettable else None)
        return Collector(env, actor, frames_per_batch=cfg.frames_per_batch, total_frames=total_frames, device=cfg.device, storing_device="cpu", env_device="cpu", auto_register_policy_transforms=False)
    if novelty is not None:
        # Workers must hold the very storages the trainer updates: share them,
        # and fork the workers (spawn would pickle the estimator by value, and
        # cannot pickle spectral-norm parametrizations at all).
        novelty.estimator.share_memory()
        torch.multiprocessing.set_start_method("fork", force=True)
    per_worker = cfg.num_envs // cfg.num_workers
    fns = [functools.partial(make_worker_env, cfg, w, per_worker, novelty) for w in range(cfg.num_workers)]
    return MultiSyncCollector(
        fns, actor, frames_per_batch=cfg.frames_per_batch, total_frames=total_frames, device="cpu", storing_device="cpu", cat_results=0,
        auto_register_policy_transforms=False,
        # the recipe calls update_policy_weights_() after each update: workers copy the
        # new weights between two policy calls, never reading a half-updated policy
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )


@torch.no_grad()
def evaluate(cfg: PPOConfig, actor, env: EnvBase) -> dict[str, float]:
    """One episode of the deterministic policy (mode of the action distribution),
    capped at ``eval_max_steps``: ``eval/episode_return``, ``eval/episode_length``
    and, for robotics, ``eval/success``."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(cfg.eval_max_steps, actor, break_when_any_done=True)
    nxt = td.get("next")
    out = {"eval/episode_return": float(nxt.get("reward").sum()), "eval/episode_length": float(td.shape[-1])}
    if "is_success" in nxt.keys():
        out["eval/success"] = float(nxt.get("is_success")[-1].float().max())
    return out


def _popcount(x: torch.Tensor) -> torch.Tensor:
    return sum((x >> b) & 1 for b in range(8))


class ExplorationMetrics:
    """Exploration metrics of the collected batches, cumulative over the run.

    Every task: ``train/episode_return`` (game score), ``train/episodes`` and,
    for robotics, ``train/success_rate`` of the episodes that ended in the batch.

    Montezuma (from the ``ram_cell`` RAM bytes room, x, y, inventory):

    * ``train/binned_cells``: distinct ``(room, x // 8, y // 8)`` cells. At
      1-pixel resolution (``train/cells_visited``, kept for old runs) jumps,
      falls and death animations each add dozens of cells: 21 % of a random
      policy's cells fall in the 12 steps before a life is lost. 8-pixel bins
      (``CELL_BIN``) count places, not poses; Go-Explore bins the same way.
    * ``train/rooms_visited``, ``train/key_pickups`` (steps at which a key
      entered the inventory) and ``train/doors_opened`` (steps at which a key
      left it: a door uses one up), cumulative.

    MiniGrid (from ``agent_cell``, x, y, room): ``train/cells_visited``, the
    distinct grid cells the agent has stood on, and ``train/rooms_visited``
    (MultiRoom's rooms; other layouts count as one).

    Robotics (from the env's ``object_position`` / ``object_displacement``):
    ``train/object_moved_rate``, the share of the batch's ended episodes in
    which the object got more than 2 cm (``OBJECT_MOVED``) from its start, and
    ``train/object_cells``, distinct 2 cm cubes (``OBJECT_BIN``) the object
    has been in.
    """

    def __init__(self):
        self.rooms: set[int] = set()
        self.cells: set[tuple[int, int, int]] = set()
        self.visits: dict[tuple[int, int], int] = {}  # MiniGrid: steps spent on each (x, y)
        self.binned: set[tuple[int, int, int]] = set()
        self.object_cells: set[tuple[int, int, int]] = set()
        self.key_pickups = 0
        self.doors_opened = 0

    def state_dict(self) -> dict:
        return {
            "rooms": sorted(self.rooms), "cells": [list(c) for c in sorted(self.cells)], "binned": [list(c) for c in sorted(self.binned)],
            "object_cells": [list(c) for c in sorted(self.object_cells)], "key_pickups": self.key_pickups, "doors_opened": self.doors_opened,
            "visits": [[x, y, n] for (x, y), n in sorted(self.visits.items())],
        }

    def load_state_dict(self, state: dict) -> None:
        self.rooms = set(state["rooms"])
        self.cells = {tuple(c) for c in state["cells"]}
        self.binned = {tuple(c) for c in state.get("binned", ())}
        self.object_cells = {tuple(c) for c in state.get("object_cells", ())}
        self.key_pickups = int(state.get("key_pickups", 0))
        self.doors_opened = int(state.get("doors_opened", 0))
        self.visits = {(x, y): n for x, y, n in state.get("visits", ())}

    def __call__(self, batch: TensorDictBase) -> dict[str, float]:
        nxt = batch.get("next")
        done = nxt.get("done").squeeze(-1)
        out: dict[str, float] = {}
        if done.any():
            out["train/episode_return"] = float(nxt.get("episode_reward").squeeze(-1)[done].mean())
            out["train/episodes"] = float(done.sum())
            if "is_success" in nxt.keys():
                out["train/success_rate"] = float(nxt.get("is_success").reshape(done.shape)[done].float().mean())
            if "object_displacement" in nxt.keys():
                moved = nxt.get("object_displacement").reshape(done.shape)[done] > OBJECT_MOVED
                out["train/object_moved_rate"] = float(moved.float().mean())
        if "object_position" in nxt.keys():
            pos = torch.div(nxt.get("object_position").reshape(-1, 3), OBJECT_BIN, rounding_mode="floor").long()
            self.object_cells.update(map(tuple, pos.unique(dim=0).tolist()))
            out["train/object_cells"] = float(len(self.object_cells))
        if "reset_from_memory" in nxt.keys():
            flags = nxt.get("reset_from_memory").reshape(done.shape)
            if done.any():
                out["train/episodes_from_memory"] = float(flags[done].float().mean())
            mem = nxt.get("memory_novelty")[..., -1, :].reshape(-1, 3)  # last step of each env
            out["novelty/memory_min"], out["novelty/memory_mean"], out["novelty/memory_max"] = (float(v) for v in mem.mean(0))
            out["novelty/memory_near_death"] = float(nxt.get("memory_near_death")[..., -1, :].mean())
        if "agent_cell" in nxt.keys():
            cells = nxt.get("agent_cell").reshape(-1, 3)
            xy, counts = cells[:, :2].unique(dim=0, return_counts=True)
            for (x, y), n in zip(xy.tolist(), counts.tolist()):
                self.visits[(x, y)] = self.visits.get((x, y), 0) + n
            self.cells.update(map(tuple, xy.tolist()))
            self.rooms.update(cells[:, 2].unique().tolist())
            out["train/cells_visited"] = float(len(self.cells))
            out["train/rooms_visited"] = float(len(self.rooms))
        if "ram_cell" in nxt.keys():
            ram = nxt.get("ram_cell").reshape(-1, nxt.get("ram_cell").shape[-1])
            cells = ram[:, :3]
            self.cells.update(map(tuple, cells.unique(dim=0).tolist()))
            binned = torch.stack([cells[:, 0], cells[:, 1] // CELL_BIN, cells[:, 2] // CELL_BIN], -1)
            self.binned.update(map(tuple, binned.unique(dim=0).tolist()))
            self.rooms.update(cells[:, 0].unique().tolist())
            out["train/rooms_visited"] = float(len(self.rooms))
            out["train/cells_visited"] = float(len(self.cells))
            out["train/binned_cells"] = float(len(self.binned))
            if ram.shape[-1] >= 4 and "ram_cell" in batch.keys():
                keys_now = ram[:, 3] & MONTEZUMA_KEY_BITS
                keys_before = batch.get("ram_cell").reshape(ram.shape)[:, 3] & MONTEZUMA_KEY_BITS  # the state the step acted in
                self.key_pickups += int(((keys_now & ~keys_before) != 0).sum())
                self.doors_opened += int((_popcount(keys_now) < _popcount(keys_before)).sum())  # a door uses up a key
                out["train/key_pickups"] = float(self.key_pickups)
                out["train/doors_opened"] = float(self.doors_opened)
        return out
