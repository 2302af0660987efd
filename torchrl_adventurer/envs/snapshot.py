"""Snapshots of env state for the resettable premise (Appendix A of Liu & Liu),
and the one adapter that reaches into TorchRL's and gymnasium's internals.

``snapshot(env)`` / ``restore(env, state)`` work on a TorchRL ``GymEnv`` /
``GymWrapper`` (or a ``TransformedEnv`` around one), on this package's factory
envs and on the gymnasium env under them:

* this package's snapshot-capable wrappers, found anywhere in the gymnasium
  wrapper chain: :class:`~torchrl_adventurer.envs.atari.AtariFrames` (its frame
  stack, step count and lives count with the ALE state),
  :class:`~torchrl_adventurer.envs.robotics.FlatGoalObservation` and
  :class:`~torchrl_adventurer.envs.minigrid.MiniGridPixels`;
* plain gymnasium envs over ALE (``gym.make("ALE/...-v5")``:
  ``clone_state(include_rng=True)`` and the screen, which ALE does not redraw
  on ``restore_state``), gymnasium-robotics MuJoCo envs (``mj_getState`` of the
  full integration state, and the goal) and MiniGrid envs (grid, agent and
  step count).

Wrappers above the state's owner are replayed: a ``gym.ObservationWrapper``
maps the restored observation, ``TimeLimit`` counters are stored and restored,
and a wrapper whose state a snapshot cannot hold raises :class:`SnapshotError`
naming it. Every snapshot names the env id it came from; restoring it into
another env raises.

:func:`encode_state` / :func:`decode_state` turn a snapshot into a fixed-size
uint8 tensor and back, so that snapshots travel in tensordicts (through the
shared buffers of a ``ParallelEnv``): :class:`~torchrl_adventurer.envs.EnvSnapshot`
uses them.

**Private reaches.** Every touch of a private attribute (``GymWrapper._env``,
``TimeLimit._elapsed_steps``, ``MujocoRobotEnv._get_obs``) goes through
:mod:`torchrl_adventurer._compat`, the one adapter, pinned by its ``WRITTEN_FOR``.
"""

from __future__ import annotations

import pickle
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase, TransformedEnv

from .._compat import WRITTEN_FOR, elapsed_steps, gym_env_in_wrapper, robot_obs, set_elapsed_steps

__all__ = [
    "WRITTEN_FOR",
    "SnapshotError",
    "decode_state",
    "elapsed_steps",
    "encode_state",
    "base_env_of",
    "check_snapshot_env",
    "gym_env_id",
    "gym_env_of",
    "gym_sub_envs",
    "restore",
    "set_elapsed_steps",
    "snapshot",
    "snapshot_owner",
]

_HEADER = 8  # bytes of the payload length in front of an encoded state


class SnapshotError(TypeError):
    """The env cannot snapshot and restore its state."""


def base_env_of(env: EnvBase) -> EnvBase:
    """The env under every ``TransformedEnv`` layer of ``env``."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def gym_env_of(env: Any) -> gym.Env:
    """The gymnasium env (or vector env) under a TorchRL ``GymWrapper``, a
    ``TransformedEnv`` around one, or ``env`` itself if it is a gymnasium env."""
    env = base_env_of(env)
    if isinstance(env, EnvBase):
        inner = gym_env_in_wrapper(env)
        if not isinstance(inner, (gym.Env, gym.vector.VectorEnv)):
            raise SnapshotError(
                f"{type(env).__name__} is not a TorchRL wrapper of a gymnasium env; batched TorchRL envs (SerialEnv, "
                "ParallelEnv) snapshot per sub-env: put EnvSnapshot() on each sub-env"
            )
        return inner
    if isinstance(env, (gym.Env, gym.vector.VectorEnv)):
        return env
    raise SnapshotError(f"cannot snapshot a {type(env).__name__}")


def gym_sub_envs(env: Any) -> list[gym.Env]:
    """The single gymnasium envs of ``env``: one, or a ``SyncVectorEnv``'s ``envs``."""
    g = gym_env_of(env)
    if isinstance(g, gym.vector.SyncVectorEnv):
        return list(g.envs)
    if isinstance(g, gym.vector.VectorEnv):
        raise SnapshotError(
            f"{type(g).__name__} runs its envs out of reach (another process); "
            "use a SyncVectorEnv or a ParallelEnv of single envs"
        )
    return [g]


# ---------------------------------------------------------------- state owners
def gym_env_id(g: gym.Env) -> str:
    """The id a snapshot of gymnasium env ``g`` is tagged with: its spec's id, else its class's name."""
    spec = getattr(g, "spec", None)
    return spec.id if spec is not None else type(g.unwrapped).__name__


def check_snapshot_env(state: dict, g: gym.Env) -> None:
    """Refuse a snapshot taken in another env than ``g`` (by :func:`gym_env_id`)."""
    if state.get("env_id") != gym_env_id(g):
        raise ValueError(f"snapshot of {state.get('env_id')!r} cannot be restored into {gym_env_id(g)!r}")


def _is_package_wrapper(w) -> bool:
    return hasattr(type(w), "snapshot") and hasattr(type(w), "restore")


def _is_ale(u) -> bool:
    return hasattr(u, "ale") and hasattr(u, "clone_state") and hasattr(u, "restore_state")


def _is_mujoco_robot(u) -> bool:
    return all(hasattr(u, a) for a in ("model", "data", "goal", "_get_obs"))


def _is_minigrid(u) -> bool:
    return all(hasattr(u, a) for a in ("grid", "agent_pos", "agent_dir", "carrying", "step_count", "gen_obs"))


def _ale_screen(u) -> np.ndarray:
    """The observation ALE would give now, read through its public API."""
    shape = u.observation_space.shape
    if len(shape) == 3:
        return u.ale.getScreenRGB()
    if len(shape) == 2:
        return u.ale.getScreenGrayscale()
    return u.ale.getRAM()


def minigrid_state(u) -> dict:
    """Grid (doors open, keys picked up), agent position, direction, carried object and step count."""
    return {
        "grid": pickle.dumps(u.grid),
        "agent_pos": tuple(int(v) for v in u.agent_pos),
        "agent_dir": int(u.agent_dir),
        "carrying": pickle.dumps(u.carrying),
        "step_count": int(u.step_count),
    }


def set_minigrid_state(u, state: dict, *, new_episode: bool) -> None:
    u.grid = pickle.loads(state["grid"])
    u.agent_pos = state["agent_pos"]
    u.agent_dir = state["agent_dir"]
    u.carrying = pickle.loads(state["carrying"])
    u.step_count = 0 if new_episode else state["step_count"]


#: what ``mj_step`` leaves in ``mjData`` beside the state: the poses and velocities as computed at the
#: start of its last substep, before it integrated (``mj_forward`` after a restore would compute them at
#: the new positions instead). Code between two steps reads them: Fetch's mocap action starts from the
#: welded body's ``xpos`` / ``xquat``, the observations read site poses and velocities. Without them a
#: replay from a restored state differed from the live one by 5e-4 from the first step. (The other
#: stages, inertias and forces, are recomputed by the next step before anything reads them.)
MUJOCO_DERIVED = (
    "xpos", "xquat", "xmat", "xipos", "ximat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat",
    "subtree_com", "cdof", "cvel", "qacc", "sensordata",
)  # fmt: skip


def mujoco_state(u) -> dict:
    """MuJoCo's full integration state (``mj_getState`` with ``mjSTATE_INTEGRATION``:
    time, qpos, qvel, act, solver warm start, ctrl, applied forces, mocap pos /
    quat, eq_active, userdata), and the poses and velocities as the last step
    left them (:data:`MUJOCO_DERIVED`, in one array), so that a restored env
    steps as the live one did, bit for bit. The warm start and ctrl matter
    too: without them a replay drifts after a few steps."""
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(u.model, spec))
    mujoco.mj_getState(u.model, u.data, state, spec)
    derived = np.concatenate([getattr(u.data, name).ravel() for name in MUJOCO_DERIVED])
    return {"integration": state, "derived": derived}


def set_mujoco_state(u, state: dict | np.ndarray) -> None:
    """Restore a :func:`mujoco_state` (a bare integration state, as snapshots kept
    before the derived quantities were added, is restored and forwarded)."""
    import mujoco

    integration, derived = (state["integration"], state["derived"]) if isinstance(state, dict) else (state, None)
    mujoco.mj_setState(u.model, u.data, integration, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(u.model, u.data)  # every derived quantity the snapshot does not hold, from the state
    if derived is not None:
        start = 0
        for name in MUJOCO_DERIVED:
            target = getattr(u.data, name)
            target[...] = derived[start : start + target.size].reshape(target.shape)
            start += target.size


def _chain(g: gym.Env) -> list[gym.Env]:
    """The wrapper chain from the outermost wrapper to the unwrapped env."""
    out = [g]
    while isinstance(out[-1], gym.Wrapper):
        out.append(out[-1].env)
    return out


def snapshot_owner(env: Any) -> gym.Env:
    """What holds the state of ``env``: this package's snapshot-capable wrapper,
    or the unwrapped env when it is an ALE, MuJoCo robotics or MiniGrid env;
    raises :class:`SnapshotError` if none."""
    chain = _chain(gym_sub_envs(env)[0] if not isinstance(env, gym.Env) else env)
    for w in chain:
        if _is_package_wrapper(w):
            return w
    u = chain[-1]
    if _is_ale(u) or _is_mujoco_robot(u) or _is_minigrid(u):
        return u
    raise SnapshotError(
        f"env {gym_env_id(chain[0])!r} cannot snapshot its state: snapshots cover ALE, gymnasium-robotics MuJoCo and "
        "MiniGrid envs (plain or from torchrl_adventurer.envs.factory)"
    )


def _above(g: gym.Env, owner: gym.Env) -> list[gym.Env]:
    """The wrappers above ``owner``, outermost first; refuses one whose state a snapshot cannot hold."""
    chain = _chain(g)
    above = chain[: chain.index(owner)]
    for w in above:
        if isinstance(
            w,
            (
                gym.ObservationWrapper,
                gym.RewardWrapper,
                gym.ActionWrapper,
                gym.wrappers.TimeLimit,
                gym.wrappers.OrderEnforcing,
                gym.wrappers.PassiveEnvChecker,
            ),
        ):
            continue
        raise SnapshotError(
            f"cannot restore through the {type(w).__name__} wrapper of {gym_env_id(g)!r}: "
            "its state is not in the snapshot"
        )
    return above


def _gym_snapshot(g: gym.Env) -> dict:
    owner = snapshot_owner(g)
    above = _above(g, owner)
    if _is_package_wrapper(owner):
        inner = owner.snapshot()
    elif _is_ale(owner):
        inner = {"ale_state": owner.clone_state(include_rng=True), "screen": _ale_screen(owner).copy()}
    elif _is_mujoco_robot(owner):
        inner = {"mj_state": mujoco_state(owner), "goal": np.array(owner.goal, copy=True)}
    else:
        inner = minigrid_state(owner)
    limits = [elapsed_steps(w) for w in above if isinstance(w, gym.wrappers.TimeLimit)]
    return {"env_id": gym_env_id(g), "inner": inner, "time_limits": limits}


def _gym_restore(g: gym.Env, state: dict, *, new_episode: bool):
    check_snapshot_env(state, g)
    owner = snapshot_owner(g)
    above = _above(g, owner)
    inner = state["inner"]
    if _is_package_wrapper(owner):
        obs = owner.restore(inner, new_episode=new_episode)
    elif _is_ale(owner):
        owner.restore_state(inner["ale_state"])
        obs = inner["screen"].copy()
    elif _is_mujoco_robot(owner):
        set_mujoco_state(owner, inner["mj_state"])
        owner.goal = np.array(inner["goal"], copy=True)
        obs = robot_obs(owner)
    else:
        set_minigrid_state(owner, inner, new_episode=new_episode)
        obs = owner.gen_obs()
    limits = iter(state["time_limits"])
    for w in above:
        if isinstance(w, gym.wrappers.TimeLimit):
            stored = next(limits)
            set_elapsed_steps(w, 0 if new_episode and stored is not None else stored)
    for w in reversed(above):
        if isinstance(w, gym.ObservationWrapper):
            obs = w.observation(obs)
    return obs


# ---------------------------------------------------------------- public API
def snapshot(env: Any) -> dict:
    """The state of a single env (a TorchRL wrapper of one gymnasium env, or the
    gymnasium env), enough to :func:`restore` it exactly."""
    subs = gym_sub_envs(env) if not isinstance(env, gym.Env) else [env]
    if len(subs) != 1:
        raise SnapshotError(
            f"snapshot takes a single env, got {len(subs)} envs in one; snapshot each of gym_sub_envs(env)"
        )
    return _gym_snapshot(subs[0])


def restore(env: Any, state: dict, *, new_episode: bool = False):
    """Restore ``state``; returns the observation there (a TensorDict of the
    observation keys for a TorchRL env, the gymnasium observation otherwise).

    ``new_episode=True`` restarts the episode step count (the time limit) at 0,
    so the restored state begins a full-length episode; the default keeps the
    stored count, for an exact replay."""
    if isinstance(env, gym.Env):
        return _gym_restore(env, state, new_episode=new_episode)
    subs = gym_sub_envs(env)
    if len(subs) != 1:
        raise SnapshotError(f"restore takes a single env, got {len(subs)} envs in one")
    obs = _gym_restore(subs[0], state, new_episode=new_episode)
    base = base_env_of(env)
    return TensorDict(base.read_obs(obs), batch_size=base.batch_size)


def encode_state(state: dict, out: torch.Tensor) -> torch.Tensor:
    """Write a snapshot into the uint8 tensor ``out`` (its length is the capacity)."""
    payload = pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL)
    n = len(payload)
    if n + _HEADER > out.numel():
        raise ValueError(
            f"an env state of {n + _HEADER} bytes does not fit the {out.numel()} bytes reserved: "
            f"give EnvSnapshot(capacity=...) at least {n + _HEADER}"
        )
    out[:_HEADER] = torch.frombuffer(bytearray(n.to_bytes(_HEADER, "little")), dtype=torch.uint8)
    out[_HEADER : _HEADER + n] = torch.frombuffer(bytearray(payload), dtype=torch.uint8)
    return out


def decode_state(data: torch.Tensor) -> dict:
    """The snapshot :func:`encode_state` wrote into ``data``."""
    flat = data.reshape(-1)
    n = int.from_bytes(bytes(flat[:_HEADER].tolist()), "little")
    if n == 0 or n + _HEADER > flat.numel():
        raise ValueError("this tensor holds no encoded env state (was it written by EnvSnapshot?)")
    return pickle.loads(flat[_HEADER : _HEADER + n].numpy().tobytes())


def encoded_size(state: dict) -> int:
    return len(pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL)) + _HEADER
