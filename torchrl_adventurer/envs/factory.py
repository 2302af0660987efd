"""TorchRL env factory for the paper's tasks and MiniGrid: ``make_env(name, num_envs=...)``,
and :func:`task_spec`, the one home of what a task's name implies."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs import Compose, EnvBase, GymWrapper, RewardSum, SerialEnv, SignTransform, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader

from .. import keys as K
from .atari import ATARI_GAMES, make_atari_gym
from .minigrid import MINIGRID_OBS, MINIGRID_TASKS, make_minigrid_gym
from .robotics import ROBOTICS_TASKS, make_robotics_gym

__all__ = [
    "ENV_NAMES",
    "PPO_DEFAULTS",
    "TaskSpec",
    "make_env",
    "make_single_env",
    "make_task",
    "make_vector_env",
    "task_spec",
]

ENV_NAMES = ("montezuma", "gravitar", "solaris", "fetch_pick_and_place", "hand_manipulate_block", *MINIGRID_TASKS)


#: CleanRL's ``ppo_atari`` settings with RND's extrinsic discount (Burda et al. 2018), for pixels
_PPO_ATARI = {
    "lr": 2.5e-4,
    "gamma_ext": 0.999,
    "ppo_epochs": 4,
    "num_minibatches": 4,
    "clip_epsilon": 0.1,
    "entropy_coef": 0.01,
    "policy_obs_norm": False,
    "policy_scale": "state",  # (discrete actions: unused)
}
#: The PPO settings each task family implies: what the config's ``none`` for
#: these keys resolves to (``PPOConfig``), each family's with its source.
#: Atari and MiniGrid: :data:`_PPO_ATARI`. Robotics (50- and 100-step
#: goal-conditioned episodes): continuous-control PPO as stable-baselines3
#: runs it (10 epochs of 64-state minibatches, clip 0.2, no entropy bonus,
#: lr 3e-4, gamma 0.99, normalised observations). On FetchReachDense these
#: reached 0.85 training success at 20-30k steps, SB3's own PPO 0.56 and the
#: Atari settings 0.01 (one seed each, ``benchmarks/reference_ppo.py``,
#: docs/results.md). The scale is a learned parameter, not the MLP's output:
#: on FetchReachDense over 3 seeds the state-dependent scale fell back from
#: 0.99 to 0.93 by 200k steps (entropy -14 to -17, an update's approximate KL
#: 7-9), the state-independent one held 1.00, as SB3 did.
PPO_DEFAULTS: dict[str, dict[str, object]] = {
    "atari": _PPO_ATARI,
    "minigrid": _PPO_ATARI,
    "robotics": {
        "lr": 3e-4,
        "gamma_ext": 0.99,
        "ppo_epochs": 10,
        "num_minibatches": 16,
        "clip_epsilon": 0.2,
        "entropy_coef": 0.0,
        "policy_obs_norm": True,
        "policy_scale": "parameter",
    },
}


@dataclass(frozen=True)
class TaskSpec:
    """What a task's name implies, decided here once and asked for everywhere.

    Attributes:
        family: ``atari``, ``robotics`` or ``minigrid``.
        obs_key: the observation the policy and the novelty estimator read.
        image: whether that observation is a ``[C, H, W]`` uint8 image.
        estimator_frames: the newest channels of the observation the estimator
            scores (Atari: the newest of the 4 stacked frames, RND's choice);
            ``None``: the whole observation.
        sign_clip: whether ``clip_reward`` applies (Atari's scores; robotics and
            MiniGrid rewards are already in [-1, 1]).
        metrics: the exploration metrics the task supports (what
            :class:`~torchrl_adventurer.metrics.ExplorationMetrics` can log from
            its envs' keys), the ones the exploration benchmark aggregates.
    """

    family: Literal["atari", "robotics", "minigrid"]
    obs_key: NestedKey
    image: bool
    estimator_frames: int | None
    sign_clip: bool
    metrics: tuple[str, ...] = ("train/episode_return",)

    @property
    def kind(self) -> str:
        """``"pixels"`` or ``"vector"``: what the estimator and the policy read."""
        return "pixels" if self.image else "vector"

    @property
    def ppo(self) -> dict[str, object]:
        """The PPO settings the task implies (:data:`PPO_DEFAULTS`): what the config's ``none`` resolves to."""
        return dict(PPO_DEFAULTS[self.family])


def task_spec(name: str, *, minigrid_obs: str = "pixels") -> TaskSpec:
    """The :class:`TaskSpec` of a task name (``ENV_NAMES``, an ``ALE/...``,
    ``Fetch...`` / ``Hand...`` or ``MiniGrid-...`` id). ``minigrid_obs``
    (MiniGrid only): ``pixels``, or ``symbolic``, the view's cell encodings
    under ``"symbolic"`` (:class:`~torchrl_adventurer.envs.minigrid.MiniGridSymbolic`)."""
    if minigrid_obs not in MINIGRID_OBS:
        raise ValueError(f"minigrid_obs={minigrid_obs!r} is not one of {', '.join(MINIGRID_OBS)}")
    minigrid = name in MINIGRID_TASKS or name.startswith("MiniGrid-")
    if minigrid_obs != "pixels" and not minigrid:
        raise ValueError(f"minigrid_obs={minigrid_obs} is a MiniGrid option, and {name!r} is not a MiniGrid task")
    if name == "montezuma" or "MontezumaRevenge" in name:  # the RAM cells give rooms, cells, keys and doors
        return TaskSpec(
            "atari",
            K.PIXELS,
            True,
            1,
            True,
            (
                "train/binned_cells",
                "train/rooms_visited",
                "train/key_pickups",
                "train/doors_opened",
                "train/episode_return",
            ),
        )
    if name in ATARI_GAMES or name.startswith("ALE/"):
        return TaskSpec("atari", K.PIXELS, True, 1, True)
    if name in ROBOTICS_TASKS or name.startswith(("Fetch", "Hand")):
        # the Hand's goal is an orientation: how often the block turned a quarter turn, and how many turns it took
        hand = ROBOTICS_TASKS.get(name, name).startswith("Hand")
        turns = ("train/object_turned_rate", "train/turn_cells") if hand else ()
        return TaskSpec(
            "robotics",
            K.OBSERVATION,
            False,
            None,
            False,
            ("train/object_moved_rate", "train/object_cells", *turns, "train/success_rate", "eval/success"),
        )
    if minigrid:
        return TaskSpec(
            "minigrid",
            K.SYMBOLIC if minigrid_obs == "symbolic" else K.PIXELS,
            True,
            None,
            False,
            ("train/success_rate", "train/cells_visited", "train/rooms_visited", "train/episode_return"),
        )
    raise ValueError(f"unknown env {name!r}; known: {', '.join(ENV_NAMES)}")


def _gym_env(
    name: str,
    *,
    seed: int,
    sticky_prob: float,
    max_episode_steps: int | None,
    layout_seed: int | None,
    minigrid_obs: str = "pixels",
):
    """The task's gymnasium env (before TorchRL wraps it) and its info keys' specs."""
    family = task_spec(name, minigrid_obs=minigrid_obs).family
    if family == "minigrid":
        env = make_minigrid_gym(
            name, obs=minigrid_obs, layout_seed=layout_seed, max_episode_steps=max_episode_steps, seed=seed
        )
        return env, {K.IS_SUCCESS: ()}
    if family == "atari":
        return make_atari_gym(name, sticky_prob=sticky_prob, max_episode_steps=max_episode_steps or 4500, seed=seed), {}
    env = make_robotics_gym(name, max_episode_steps=max_episode_steps, seed=seed)
    info = {
        K.IS_SUCCESS: (),
        K.OBJECT_POSITION: (3,),
        K.OBJECT_DISPLACEMENT: (),
        **({K.GRIPPER_POSITION: (3,)} if env.fetch else {K.OBJECT_TURN: (3,), K.OBJECT_ROTATION: ()}),
    }
    return env, info


def _wrap(
    gym_env, info_shapes: dict[str, tuple[int, ...]], batch: tuple[int, ...], *, discrete: bool, seed: int
) -> EnvBase:
    env = GymWrapper(gym_env, categorical_action_encoding=True) if discrete else GymWrapper(gym_env)
    if info_shapes:
        info = {k: Unbounded((*batch, *shape)) for k, shape in info_shapes.items()}
        env.set_info_dict_reader(default_info_dict_reader(list(info), spec=info))
    env.set_seed(seed)
    return env


def make_single_env(
    name: str,
    *,
    seed: int = 0,
    sticky_prob: float = 0.25,
    max_episode_steps: int | None = None,
    layout_seed: int | None = 1,
    minigrid_obs: str = "pixels",
) -> EnvBase:
    """One TorchRL env (``GymWrapper``) of a task, seeded. ``layout_seed``
    (MiniGrid only): every episode on the layout of this seed; ``None``, a new
    layout each episode. ``minigrid_obs`` (MiniGrid only): ``pixels`` or
    ``symbolic`` (:func:`task_spec`)."""
    gym_env, info = _gym_env(
        name,
        seed=seed,
        sticky_prob=sticky_prob,
        max_episode_steps=max_episode_steps,
        layout_seed=layout_seed,
        minigrid_obs=minigrid_obs,
    )
    return _wrap(gym_env, info, (), discrete=task_spec(name).family != "robotics", seed=seed)


def make_vector_env(
    name: str,
    *,
    num_envs: int,
    seed: int = 0,
    sticky_prob: float = 0.25,
    max_episode_steps: int | None = None,
    layout_seed: int | None = 1,
    minigrid_obs: str = "pixels",
) -> EnvBase:
    """``num_envs`` envs of a task (seeds ``seed .. seed + num_envs - 1``) in one
    gymnasium ``SyncVectorEnv`` under one ``GymWrapper``.

    The same envs as :func:`make_single_env` builds, stepped in one call: on
    MiniGrid this doubled the env rate of a ``SerialEnv`` of the same envs
    (TorchRL's per-env stepping costs more than the game). Auto-reset is off
    (``AutoresetMode.DISABLED``), so TorchRL resets the done envs by mask, as
    it does a ``SerialEnv``'s: the step that ends an episode returns its true
    last observation, the reset observation comes in the next root. Rollouts
    equal a ``SerialEnv``'s step for step (``tests/envs/test_vector_env.py``)."""
    import gymnasium as gym

    made = [
        _gym_env(
            name,
            seed=seed + i,
            sticky_prob=sticky_prob,
            max_episode_steps=max_episode_steps,
            layout_seed=layout_seed,
            minigrid_obs=minigrid_obs,
        )
        for i in range(num_envs)
    ]
    fns = [functools.partial(lambda e: e, gym_env) for gym_env, _ in made]
    vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    return _wrap(vec, made[0][1], (num_envs,), discrete=task_spec(name).family != "robotics", seed=seed)


def _single_env(name: str, *, snapshots: bool, **kwargs) -> EnvBase:
    from .memory import EnvSnapshot

    env = make_single_env(name, **kwargs)
    return TransformedEnv(env, EnvSnapshot()) if snapshots else env


def make_env(
    name: str,
    *,
    num_envs: int = 1,
    seed: int = 0,
    sticky_prob: float = 0.25,
    max_episode_steps: int | None = None,
    clip_reward: bool = False,
    layout_seed: int | None = 1,
    minigrid_obs: str = "pixels",
    vector: bool = False,
    snapshots: bool = False,
    batched: bool = False,
) -> EnvBase:
    """``num_envs`` copies in a ``SerialEnv`` (seeds ``seed .. seed + num_envs - 1``),
    with ``episode_reward`` (RewardSum, the game score) and, with
    ``clip_reward`` on a task whose spec says ``sign_clip`` (Atari), the
    ``reward`` the agent learns from sign-clipped after it
    (TorchRL's ``SignTransform``; RND and CleanRL clip Atari rewards this way,
    so the key's +100 weighs as much as any other event).

    ``minigrid_obs="symbolic"`` (MiniGrid) observes the view's cell
    encodings instead of its pixels (:func:`task_spec`).
    ``vector=True`` steps the envs in one ``SyncVectorEnv``
    (:func:`make_vector_env`: the same rollouts, faster). ``snapshots=True``
    puts an :class:`~torchrl_adventurer.envs.EnvSnapshot` first on the
    gymnasium-backed env(s), for :class:`~torchrl_adventurer.envs.ResetToNovelState`.
    ``batched=True`` gives one env a batch dim too (``[1]``), as collector
    workers need: a ``MultiSyncCollector`` concatenates workers' batches along
    dim 0, and batch-less workers' ``[T]`` rollouts would come out as one flat
    ``[N * T]`` batch, over which GAE would run across workers."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    from .memory import EnvSnapshot

    kw = dict(
        sticky_prob=sticky_prob, max_episode_steps=max_episode_steps, layout_seed=layout_seed, minigrid_obs=minigrid_obs
    )
    transforms = [RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if vector and (num_envs > 1 or batched):
        base = make_vector_env(name, num_envs=num_envs, seed=seed, **kw)
    elif num_envs > 1 or batched:
        fns = [functools.partial(_single_env, name, seed=seed + i, snapshots=snapshots, **kw) for i in range(num_envs)]
        base, snapshots = SerialEnv(num_envs, fns), False  # the sub-envs carry the snapshots
    else:
        base = make_single_env(name, seed=seed, **kw)
    if snapshots:
        transforms.insert(0, EnvSnapshot())
    if clip_reward and task_spec(name).sign_clip:
        transforms.append(SignTransform(in_keys=["reward"], out_keys=["reward"]))
    return TransformedEnv(base, Compose(*transforms))


def make_task(name: str, **kwargs) -> tuple[EnvBase, TaskSpec]:
    """:func:`make_env` with the task's :class:`TaskSpec`: the env, and what a
    pipeline needs to know of it (the observation key, the frames the
    estimator sees, pixels or vector, the metrics it supports)."""
    return make_env(name, **kwargs), task_spec(name, minigrid_obs=kwargs.get("minigrid_obs", "pixels"))
