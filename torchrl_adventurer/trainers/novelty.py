"""The novelty side of a run: the estimator in its transform, and its input normaliser's warm-up."""

from __future__ import annotations

import torch
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.utils import RandomPolicy

from ..envs.factory import TaskSpec
from ..envs.intrinsic import NoveltyTransform
from ..novelty import make_estimator

__all__ = ["make_novelty", "warm_up_normalizer"]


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
    if steps_per_env == 0 or not novelty.estimator.normalizes_inputs:
        return 0
    n = env.batch_size.numel()
    per_batch = n * min(rollout_steps, steps_per_env)
    collector = Collector(
        env,
        RandomPolicy(env.full_action_spec),
        frames_per_batch=per_batch,
        total_frames=n * steps_per_env,
        auto_register_policy_transforms=False,
    )
    done, device = 0, next(novelty.estimator.parameters()).device
    for batch in collector:
        novelty.estimator.update_normalizer(novelty.visited_states(batch).to(device))
        done += batch.numel()
    collector.shutdown()
    return done
