"""Factories and helpers of the PPO recipe, importable by tests and users."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from .config import PPOConfig
from .envs.factory import is_atari, make_env, novelty_key
from .envs.memory import NoveltyMemory, ResetToNovelState
from .envs.novelty import NoveltyTransform
from .novelty import make_estimator

__all__ = ["ExplorationMetrics", "evaluate", "make_novelty", "make_collector", "make_worker_env", "estimator_input"]


def make_novelty(cfg: PPOConfig, env: EnvBase) -> NoveltyTransform | None:
    """The configured estimator wrapped in a :class:`NoveltyTransform` (``None`` for plain PPO).

    Atari estimators see the newest frame (``last_frames=1``, RND's choice)."""
    if cfg.novelty == "none":
        return None
    key = novelty_key(cfg.env)
    obs_shape = tuple(env.observation_spec[key].shape)
    shape = (1, *obs_shape[-2:]) if is_atari(cfg.env) else obs_shape[-1:]
    kwargs = dict(cfg.extra)
    if cfg.novelty == "bigan":
        kwargs.setdefault("alpha", cfg.alpha)
    estimator = make_estimator(cfg.novelty, shape, **kwargs)
    return NoveltyTransform(estimator, in_keys=[key], last_frames=1 if is_atari(cfg.env) else None)


def estimator_input(cfg: PPOConfig, batch: TensorDictBase) -> torch.Tensor:
    """The visited states of a batch, as the estimator reads them."""
    obs = batch.get(("next", novelty_key(cfg.env)))
    return obs[..., -1:, :, :] if is_atari(cfg.env) else obs


def _copy(novelty: NoveltyTransform) -> NoveltyTransform:
    return NoveltyTransform(novelty.estimator, in_keys=novelty.in_keys, last_frames=novelty.last_frames)


def make_worker_env(cfg: PPOConfig, worker: int, num_envs: int, novelty: NoveltyTransform | None) -> EnvBase:
    """A worker's envs; with ``novelty`` the estimator scores inside the worker
    (one batch over the worker's envs per step).

    With ``cfg.resettable`` a ``ResetToNovelState`` follows the novelty, with a
    :class:`NoveltyMemory` whose epoch is the worker's share of one collector batch."""
    kwargs = dict(num_envs=num_envs, seed=cfg.seed + 1000 * worker, sticky_prob=cfg.sticky_prob, max_episode_steps=cfg.max_episode_steps or None)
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
    if cfg.collector == "single":
        env = make_worker_env(cfg, 0, cfg.num_envs, novelty if cfg.resettable else None)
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


class ExplorationMetrics:
    """Episode returns, success rates and (Montezuma) rooms / RAM cells visited so far."""

    def __init__(self):
        self.rooms: set[int] = set()
        self.cells: set[tuple[int, int, int]] = set()

    def state_dict(self) -> dict:
        return {"rooms": sorted(self.rooms), "cells": [list(c) for c in sorted(self.cells)]}

    def load_state_dict(self, state: dict) -> None:
        self.rooms = set(state["rooms"])
        self.cells = {tuple(c) for c in state["cells"]}

    def __call__(self, batch: TensorDictBase) -> dict[str, float]:
        nxt = batch.get("next")
        done = nxt.get("done").squeeze(-1)
        out: dict[str, float] = {}
        if done.any():
            out["train/episode_return"] = float(nxt.get("episode_reward").squeeze(-1)[done].mean())
            out["train/episodes"] = float(done.sum())
            if "is_success" in nxt.keys():
                out["train/success_rate"] = float(nxt.get("is_success").reshape(done.shape)[done].float().mean())
        if "reset_from_memory" in nxt.keys():
            flags = nxt.get("reset_from_memory").reshape(done.shape)
            if done.any():
                out["train/episodes_from_memory"] = float(flags[done].float().mean())
            mem = nxt.get("memory_novelty")[..., -1, :].reshape(-1, 3)  # last step of each env
            out["novelty/memory_min"], out["novelty/memory_mean"], out["novelty/memory_max"] = (float(v) for v in mem.mean(0))
        if "ram_cell" in nxt.keys():
            cells = nxt.get("ram_cell").reshape(-1, 3).tolist()
            self.cells.update(map(tuple, cells))
            self.rooms.update(c[0] for c in cells)
            out["train/rooms_visited"] = float(len(self.rooms))
            out["train/cells_visited"] = float(len(self.cells))
        return out

