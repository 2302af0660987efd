"""gymnasium-robotics tasks (Fetch, Shadow Hand) with a flat goal-conditioned observation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from .._compat import elapsed_steps, robot_obs, set_elapsed_steps
from .snapshot import check_snapshot_env, gym_env_id, mujoco_state, set_mujoco_state

__all__ = ["ROBOTICS_TASKS", "FlatGoalObservation", "make_robotics_gym", "rotation_angle"]

ROBOTICS_TASKS = {
    "fetch_pick_and_place": "FetchPickAndPlace-v4",
    "hand_manipulate_block": "HandManipulateBlock-v1",
}


class FlatGoalObservation(gym.ObservationWrapper):
    """Concatenates ``observation``, ``desired_goal`` and ``achieved_goal`` into one
    float32 vector ``observation`` (31 values for FetchPickAndPlace). The env's
    sparse reward and ``info["is_success"]`` are untouched.

    For the exploration metrics, ``info`` also carries ``object_position`` (the
    first 3 values of ``achieved_goal``: the object's or block's position) and
    ``object_displacement``, the largest distance the object has been from
    where the episode started it (metres). In FetchPickAndPlace a random arm
    rarely touches the cube; a moved object is the first sign of exploration.
    On the Fetch tasks ``info`` carries ``gripper_position`` too (the first 3
    values of Fetch's ``observation``, ``grip_pos``): where the arm went. On
    the Hand tasks, whose goal is an orientation, ``info`` carries
    ``object_turn``, the rotation from the block's orientation at the
    episode's start to its orientation now (Euler angles of the quaternions
    in ``achieved_goal[3:7]``), and ``object_rotation``, the largest angle it
    has turned from there (radians). The start orientation is uniformly
    random and so is the goal's, so the turn is what the policy has to
    produce."""

    KEYS = ("observation", "desired_goal", "achieved_goal")

    def __init__(self, env: gym.Env):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or not all(k in space.spaces for k in self.KEYS):
            raise ValueError(f"FlatGoalObservation needs a goal-conditioned Dict space with {self.KEYS}, got {space}")
        dim = sum(int(np.prod(space[k].shape)) for k in self.KEYS)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.fetch = gym_env_id(self.env).startswith("Fetch")
        if not self.fetch:
            from gymnasium_robotics.utils import rotations  # the envs' own (w, x, y, z) convention

            self._rot = rotations

    def observation(self, obs):
        return np.concatenate([np.asarray(obs[k], np.float32).ravel() for k in self.KEYS])

    def _track(self, obs: dict, info: dict, *, start: bool) -> dict:
        pos = np.asarray(obs["achieved_goal"], np.float32).ravel()[:3]
        if start:
            self._start, self._moved = pos.copy(), 0.0
        self._moved = max(self._moved, float(np.linalg.norm(pos - self._start)))
        info = {**info, "object_position": pos, "object_displacement": np.float32(self._moved)}
        if self.fetch:
            info["gripper_position"] = np.asarray(obs["observation"], np.float32).ravel()[:3]
        else:
            quat = np.asarray(obs["achieved_goal"], np.float64).ravel()[3:7]
            if start:
                self._start_quat, self._turned = quat.copy(), 0.0
            self._turned = max(self._turned, rotation_angle(quat, self._start_quat))
            turn = self._rot.quat_mul(self._rot.quat_conjugate(self._start_quat), quat)
            info["object_turn"] = self._rot.quat2euler(turn).astype(np.float32)
            info["object_rotation"] = np.float32(self._turned)
        return info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self.observation(obs), self._track(obs, info, start=True)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.observation(obs), reward, terminated, truncated, self._track(obs, info, start=False)

    # ---- snapshots (the resettable premise)
    def snapshot(self) -> dict:
        """MuJoCo's full integration state (:func:`~torchrl_adventurer.envs.snapshot.mujoco_state`),
        the goal and the TimeLimit step counter."""
        u = self.env.unwrapped
        tl = _time_limit(self.env)
        steps = None if tl is None else elapsed_steps(tl)
        return {
            "env_id": gym_env_id(self.env),
            "mj_state": mujoco_state(u),
            "goal": np.array(u.goal, copy=True),
            "elapsed_steps": -1 if steps is None else int(steps),
        }

    def restore(self, state: dict, *, new_episode: bool = False) -> np.ndarray:
        """Restore a :meth:`snapshot`; ``new_episode=True`` starts the TimeLimit
        count at 0 (a full episode from there) instead of the stored count."""
        u = self.env.unwrapped
        check_snapshot_env(state, self.env)
        set_mujoco_state(u, state["mj_state"])
        u.goal = np.array(state["goal"], copy=True)
        tl = _time_limit(self.env)
        if tl is not None and state["elapsed_steps"] >= 0:
            set_elapsed_steps(tl, 0 if new_episode else state["elapsed_steps"])
        obs = robot_obs(u)
        self._track(obs, {}, start=True)  # displacement counts from the restored state
        return self.observation(obs)


def rotation_angle(q: np.ndarray, q0: np.ndarray) -> float:
    """The angle (radians, in [0, pi]) of the rotation from unit quaternion ``q0`` to ``q``.

    >>> half_turn_about_x = np.array([0.0, 1.0, 0.0, 0.0])
    >>> round(rotation_angle(half_turn_about_x, np.array([1.0, 0.0, 0.0, 0.0])), 4)
    3.1416
    >>> rotation_angle(-half_turn_about_x, half_turn_about_x)  # q and -q: the same orientation
    0.0
    """
    return float(2.0 * np.arccos(np.clip(abs(np.dot(q, q0)), 0.0, 1.0)))


def _time_limit(env: gym.Env):
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        env = env.env
    return None


def make_robotics_gym(
    task: str, *, max_episode_steps: int | None = None, seed: int | None = None
) -> FlatGoalObservation:
    """Build a gymnasium-robotics task by short name or id, with a flat observation."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env_id = ROBOTICS_TASKS.get(task, task)
    if env_id not in gym.registry:
        raise ValueError(f"unknown robotics task {task!r}; known: {', '.join(ROBOTICS_TASKS)}")
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    env = FlatGoalObservation(gym.make(env_id, **kwargs))
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env
