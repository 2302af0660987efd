"""Snapshots of env state for the resettable premise (Appendix A of Liu & Liu).

``snapshot(env)`` / ``restore(env, state)`` work on a TorchRL ``GymWrapper`` /
``GymEnv`` (or a ``TransformedEnv`` around one) and on the gymnasium env under
it, as long as the gymnasium wrapper chain holds one of this package's
snapshot-capable wrappers:

* :class:`~torchrl_adventurer.envs.atari.AtariFrames` (ALE): ``cloneState(include_rng=True)``
  plus the frame stack (the screen is stale right after ``restoreState``), the
  episode step counter and the lives count;
* :class:`~torchrl_adventurer.envs.robotics.FlatGoalObservation` (MuJoCo
  robotics): qpos, qvel, act, mocap pos / quat, time, goal and the TimeLimit
  step counter, then ``mj_forward``.

Every snapshot names the env id it came from; restoring it into another env
raises.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from tensordict import TensorDict
from torchrl.envs import EnvBase, TransformedEnv

__all__ = ["snapshot", "restore", "snapshot_wrapper", "SnapshotError"]


class SnapshotError(TypeError):
    """The env cannot snapshot and restore its state."""


def _gym_env(env: Any) -> gym.Env:
    while isinstance(env, TransformedEnv):
        env = env.base_env
    if isinstance(env, EnvBase):
        inner = getattr(env, "_env", None)
        if not isinstance(inner, gym.Env):
            raise SnapshotError(f"{type(env).__name__} is not a TorchRL wrapper of a single gymnasium env (batched envs snapshot per sub-env)")
        return inner
    if isinstance(env, gym.Env):
        return env
    raise SnapshotError(f"cannot snapshot a {type(env).__name__}")


def snapshot_wrapper(env: Any):
    """The snapshot-capable gymnasium wrapper inside ``env``; raises :class:`SnapshotError` if none."""
    g = _gym_env(env)
    cur = g
    while True:
        if hasattr(type(cur), "snapshot") and hasattr(type(cur), "restore"):
            return cur
        if not isinstance(cur, gym.Wrapper):
            break
        cur = cur.env
    spec = getattr(g, "spec", None)
    raise SnapshotError(
        f"env {spec.id if spec else type(g).__name__!r} cannot snapshot its state: build it with "
        "torchrl_adventurer.envs.factory.make_single_env (ALE via AtariFrames, robotics via FlatGoalObservation)"
    )


def snapshot(env: Any) -> dict:
    """The env's current state, enough to :func:`restore` it exactly."""
    return snapshot_wrapper(env).snapshot()


def restore(env: Any, state: dict, *, new_episode: bool = False):
    """Restore ``state``; returns the observation there (a TensorDict of the
    observation keys for a TorchRL env, the gymnasium observation otherwise).

    ``new_episode=True`` restarts the episode step count (the time limit) at 0,
    so the restored state begins a full-length episode; the default keeps the
    stored count, for an exact replay."""
    obs = snapshot_wrapper(env).restore(state, new_episode=new_episode)
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    if isinstance(base, EnvBase):
        return TensorDict(base.read_obs(obs), batch_size=base.batch_size)
    return obs
