"""Factories of the collection side of a run: the novelty transform, the
workers' envs, the collector, the estimator's warm-up and policy evaluation.

They take explicit arguments (no recipe config), so a pipeline of one's own
can call them; ``recipes/ppo_adventurer.py`` maps its config onto them.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, EnvBase
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type
from torchrl.weight_update import SharedMemWeightSyncScheme

from .envs.factory import TaskSpec, make_env
from .envs.intrinsic import NoveltyTransform
from .envs.memory import NoveltyMemory, ResetToNovelState
from .novelty import make_estimator

__all__ = ["evaluate_policy", "make_collector", "make_novelty", "make_worker_env", "warm_up_normalizer"]


def make_novelty(name: str, observation_spec, task: TaskSpec, **estimator_kwargs) -> NoveltyTransform | None:
    """Estimator ``name`` (``None`` for ``"none"``, plain PPO) in a
    :class:`NoveltyTransform` that scores what ``task`` says the estimator
    sees (Atari: the newest frame, RND's choice) of the env's observation."""
    if name == "none":
        return None
    obs_shape = tuple(observation_spec[task.obs_key].shape)
    if task.image:
        shape = (task.estimator_frames or obs_shape[-3], *obs_shape[-2:])
    else:
        shape = obs_shape[-1:]
    estimator = make_estimator(name, shape, **estimator_kwargs)
    return NoveltyTransform(estimator, in_keys=[task.obs_key], last_frames=task.estimator_frames)


@torch.no_grad()
def warm_up_normalizer(novelty: NoveltyTransform, env: EnvBase, *, steps_per_env: int, rollout_steps: int = 128) -> int:
    """Fill the estimator's input normaliser with ``steps_per_env`` uniform-random
    steps of each env of ``env`` before anything is scored (RND's
    initialisation; CleanRL runs 50 x 128 random steps). Without it the first
    batch is scored on raw inputs, and Eq. 5's all-time statistics keep that
    batch's larger novelty for the whole run. Give it envs seeded apart from
    the training envs. Returns the number of states folded in (a multiple of
    one batch, at least the asked number); 0 when there is nothing to fill."""
    if steps_per_env == 0 or novelty.estimator.obs_norm is None:
        return 0
    n = env.batch_size.numel()
    per_batch = n * min(rollout_steps, steps_per_env)
    collector = Collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=per_batch, total_frames=n * steps_per_env, auto_register_policy_transforms=False)
    done = 0
    for batch in collector:
        novelty.estimator.update_normalizer(novelty.visited_states(batch))
        done += batch.numel()
    collector.shutdown()
    return done


def _copy(novelty: NoveltyTransform) -> NoveltyTransform:
    """Another transform over the same estimator (one transform object per env)."""
    return NoveltyTransform(novelty.estimator, in_keys=novelty.in_keys, last_frames=novelty.last_frames)


def make_worker_env(worker: int, name: str, *, num_envs: int, seed: int = 0, novelty: NoveltyTransform | None = None,
                    memory_size: int | None = None, memory_weighting: str = "uniform", epoch_length: int | None = None, **env_kwargs) -> EnvBase:
    """Worker ``worker``'s envs (:func:`~torchrl_adventurer.envs.factory.make_env`
    with ``env_kwargs``, seeds from ``seed + 1000 * worker``, always with a batch
    dim), scoring their novelty in the env with ``novelty``; with
    ``memory_size`` (K), the resettable premise after it: a
    :class:`NoveltyMemory` of this worker whose epoch is ``epoch_length`` steps
    (one collector batch of the worker), in a :class:`ResetToNovelState` over
    :class:`~torchrl_adventurer.envs.EnvSnapshot`. Picklable as a
    ``functools.partial``, for collector workers."""
    if memory_size is not None and novelty is None:
        raise ValueError("the resettable premise (memory_size) needs a novelty estimator to rank states by")
    env = make_env(name, num_envs=num_envs, seed=seed + 1000 * worker, snapshots=memory_size is not None, batched=True, **env_kwargs)
    if memory_size is not None:
        memory = NoveltyMemory(memory_size, weighting=memory_weighting, epoch_length=epoch_length, seed=seed + worker)
        env.append_transform(Compose(_copy(novelty), ResetToNovelState(memory)))
    elif novelty is not None:
        env.append_transform(_copy(novelty))
    return env


def make_collector(env_fn: Callable[[int], EnvBase], actor, *, frames_per_batch: int, total_frames: int, num_workers: int | None = None,
                   novelty: NoveltyTransform | None = None, device: str = "cpu", ray_collectors: int | None = None,
                   ray_address: str | None = None):
    """``env_fn(worker)`` builds a worker's envs (a ``functools.partial`` of
    :func:`make_worker_env`). ``num_workers=None``: one
    ``Collector`` in this process. Else a ``MultiSyncCollector`` of
    ``num_workers`` processes, whose policy weights follow every update through
    TorchRL's ``SharedMemWeightSyncScheme``; with ``novelty`` (an estimator
    scoring inside the workers' envs) its weights go to shared memory and the
    workers are forked, so each in-place optimiser step is what the workers
    score with next (spawn would send them a stale copy:
    :meth:`~torchrl_adventurer.novelty.NoveltyEstimator.stale_copy_reason`).
    ``actor=None``: a uniform-random policy. The policy is feed-forward, so the
    collectors add none of TorchRL's recurrent-policy transforms.

    ``ray_collectors=N``: TorchRL's ``RayCollector`` with N remote collectors
    (:class:`RayBatches`), on a local Ray instance sized to this machine or,
    with ``ray_address`` (``auto``, ``HOST:PORT``), on a running cluster. Its
    envs must not score novelty (the learner scores the collected batch), and
    the policy's weights go to the collectors through TorchRL's Ray weight sync
    at each ``update_policy_weights_()``."""
    if ray_collectors is not None:
        if novelty is not None:
            raise ValueError("on Ray the learner scores the collected batch: give the collectors' envs no NoveltyTransform (novelty=None)")
        return RayBatches(env_fn, actor, frames_per_batch=frames_per_batch, total_frames=total_frames, num_collectors=ray_collectors,
                          address=ray_address)
    if num_workers is None:
        env = env_fn(0)
        actor = RandomPolicy(env.full_action_spec) if actor is None else actor
        return Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=total_frames, device=device, storing_device="cpu", env_device="cpu",
                         auto_register_policy_transforms=False)
    if actor is None:
        raise ValueError("a multi-process collector needs a policy (a random one runs in one process: num_workers=None)")
    if novelty is not None:
        novelty.estimator.share_memory()
        torch.multiprocessing.set_start_method("fork", force=True)
    return MultiSyncCollector(
        [functools.partial(env_fn, w) for w in range(num_workers)], actor, frames_per_batch=frames_per_batch, total_frames=total_frames,
        device="cpu", storing_device="cpu", cat_results=0, auto_register_policy_transforms=False,
        # the recipe calls update_policy_weights_() after each update: workers copy the
        # new weights between two policy calls, never reading a half-updated policy
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )


class RayBatches:
    """TorchRL's ``RayCollector`` for PPO: synchronous (one batch from every
    remote collector per iteration, all collected with the same policy
    weights), its ``[collectors, envs, T]`` stack laid out ``[num_envs, T]`` as
    the other collectors lay theirs, and Ray shut down with it.

    The policy's weights travel through TorchRL's ``RayWeightSyncScheme``,
    whose process-group send needs contiguous tensors (torchrl 0.15, ray 2.60):
    the image trunk keeps its conv weights channels-last for speed, so they are
    made contiguous here (the trunk still runs channels-last inputs)."""

    def __init__(self, env_fn: Callable[[int], EnvBase], actor, *, frames_per_batch: int, total_frames: int, num_collectors: int,
                 address: str | None = None):
        try:
            import ray  # noqa: F401
            from torchrl.collectors.distributed import RayCollector
        except ImportError:
            raise ImportError("collector=ray needs Ray: pip install 'torchrl-adventurer[ray]'") from None
        import os

        if actor is None:
            raise ValueError("a Ray collector needs a policy")
        for p in actor.parameters():
            p.data = p.data.contiguous()
        init = {"address": address} if address else {"num_cpus": os.cpu_count(), "include_dashboard": False, "log_to_driver": False}
        self.collector = RayCollector(
            [functools.partial(env_fn, w) for w in range(num_collectors)], actor, frames_per_batch=frames_per_batch, total_frames=total_frames,
            num_collectors=num_collectors, sync=True, ray_init_config=init, collector_kwargs={"auto_register_policy_transforms": False},
        )

    def __iter__(self):
        for batch in self.collector:
            yield batch.reshape(-1, batch.shape[-1])

    def update_policy_weights_(self) -> None:
        self.collector.update_policy_weights_()

    def shutdown(self) -> None:
        import ray

        try:
            self.collector.shutdown()
        finally:
            if ray.is_initialized():
                ray.shutdown()


@torch.no_grad()
def evaluate_policy(actor, env: EnvBase, *, max_steps: int = 1000) -> dict[str, float]:
    """One episode of the deterministic policy (mode of the action distribution),
    capped at ``max_steps``: ``eval/episode_return``, ``eval/episode_length``
    and, where the env reports it, ``eval/success``."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(max_steps, actor, break_when_any_done=True)
    nxt = td.get("next")
    out = {"eval/episode_return": float(nxt.get("reward").sum()), "eval/episode_length": float(td.shape[-1])}
    if "is_success" in nxt.keys():
        out["eval/success"] = float(nxt.get("is_success")[-1].float().max())
    return out
