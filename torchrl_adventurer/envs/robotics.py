"""gymnasium-robotics tasks (Fetch, Shadow Hand) with a flat goal-conditioned observation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["ROBOTICS_TASKS", "FlatGoalObservation", "make_robotics_gym"]

ROBOTICS_TASKS = {
    "fetch_pick_and_place": "FetchPickAndPlace-v4",
    "hand_manipulate_block": "HandManipulateBlock-v1",
}


class FlatGoalObservation(gym.ObservationWrapper):
    """Concatenates ``observation``, ``desired_goal`` and ``achieved_goal`` into one
    float32 vector ``observation`` (31 values for FetchPickAndPlace). The env's
    sparse reward and ``info["is_success"]`` are untouched."""

    KEYS = ("observation", "desired_goal", "achieved_goal")

    def __init__(self, env: gym.Env):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or not all(k in space.spaces for k in self.KEYS):
            raise ValueError(f"FlatGoalObservation needs a goal-conditioned Dict space with {self.KEYS}, got {space}")
        dim = sum(int(np.prod(space[k].shape)) for k in self.KEYS)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)

    def observation(self, obs):
        return np.concatenate([np.asarray(obs[k], np.float32).ravel() for k in self.KEYS])

    # ---- snapshots (the resettable premise)
    def snapshot(self) -> dict:
        u = self.env.unwrapped
        data = u.data
        return {
            "env_id": self.env.spec.id if self.env.spec else type(u).__name__,
            "qpos": data.qpos.copy(), "qvel": data.qvel.copy(), "act": data.act.copy(),
            "mocap_pos": data.mocap_pos.copy(), "mocap_quat": data.mocap_quat.copy(),
            "time": float(data.time), "goal": np.array(u.goal, copy=True),
            "elapsed_steps": _time_limit(self.env)._elapsed_steps if _time_limit(self.env) else None,
        }

    def restore(self, state: dict) -> np.ndarray:
        import mujoco

        u = self.env.unwrapped
        env_id = self.env.spec.id if self.env.spec else type(u).__name__
        if state["env_id"] != env_id:
            raise ValueError(f"snapshot of {state['env_id']!r} cannot be restored into {env_id!r}")
        data = u.data
        data.qpos[:], data.qvel[:], data.act[:] = state["qpos"], state["qvel"], state["act"]
        data.mocap_pos[:], data.mocap_quat[:] = state["mocap_pos"], state["mocap_quat"]
        data.time = state["time"]
        u.goal = np.array(state["goal"], copy=True)
        mujoco.mj_forward(u.model, data)
        tl = _time_limit(self.env)
        if tl is not None and state["elapsed_steps"] is not None:
            tl._elapsed_steps = state["elapsed_steps"]
        return self.observation(u._get_obs())


def _time_limit(env: gym.Env):
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        env = env.env
    return None


def make_robotics_gym(task: str, *, max_episode_steps: int | None = None, seed: int | None = None) -> FlatGoalObservation:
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
