"""Every tensordict key this package writes or reads, named once.

The transforms, estimators' wrappers, value estimator and metrics take these
as their default keys (each can be changed where it is used: ``in_keys`` /
``out_keys`` of a transform, ``set_keys`` of :class:`~torchrl_adventurer.objectives.DualGAE`).
:data:`TORCHRL_DEFAULTS` lists the ones TorchRL's own modules also write by
default: a transform that would write one of those where something else
already does refuses when the specs are built, naming the key.
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.utils import NestedKey

# ---- observations the envs of torchrl_adventurer.envs.factory write
PIXELS = "pixels"  #: uint8 ``[C, H, W]`` frames (Atari stack, MiniGrid view)
SYMBOLIC = "symbolic"  #: MiniGrid: the 7 x 7 view's cell encodings as uint8 one-hot planes ``[20, 7, 7]``
OBSERVATION = "observation"  #: robotics: the flat goal-conditioned vector
LIVES = "lives"  #: Atari: ALE's lives count (int64 ``[1]``)
RAM_CELL = "ram_cell"  #: Montezuma: RAM bytes room, x, y, inventory, room objects
AGENT_CELL = "agent_cell"  #: MiniGrid: the agent's x, y and room index
IS_SUCCESS = "is_success"  #: robotics and MiniGrid: the step reached the goal
OBJECT_POSITION = "object_position"  #: robotics: the object's (x, y, z)
OBJECT_DISPLACEMENT = "object_displacement"  #: robotics: furthest distance from its start this episode
GRIPPER_POSITION = "gripper_position"  #: Fetch: the gripper's (x, y, z)
OBJECT_TURN = "object_turn"  #: Hand: the block's rotation from its start this episode, as Euler angles (radians)
OBJECT_ROTATION = "object_rotation"  #: Hand: largest angle (radians) the block has turned from its start this episode
EPISODE_REWARD = "episode_reward"  #: RewardSum of the game score

# ---- the intrinsic stream
NOVELTY = "novelty"  #: B(s) of the next state, ``[*batch, 1]`` (NoveltyTransform)
EPISODIC_NOVELTY = "episodic_novelty"  #: E3B's elliptical bonus of the next state (EpisodicNovelty)
COMBINED_NOVELTY = "combined_novelty"  #: global x (or +) episodic novelty (CombinedNovelty)
INTRINSIC_REWARD = "intrinsic_reward"  #: r_i (IntrinsicRewardNorm, Eq. 5; IntrinsicReturnNorm)
REWARD = "reward"  #: the extrinsic reward (TorchRL's)

# ---- the resettable premise
ENV_STATE = "env_state"  #: the encoded state each env is in (EnvSnapshot)
RESTORE_STATE = "restore_state"  #: a state to restore at reset (state key, EnvSnapshot)
RESTORE = "restore"  #: whether to restore it (state key, EnvSnapshot)
RESET_FROM_MEMORY = "reset_from_memory"  #: the running episode started from the memory
MEMORY_NOVELTY = "memory_novelty"  #: min / mean / max novelty of the previous epoch's memory
MEMORY_NEAR_DEATH = "memory_near_death"  #: share of candidates left out near a life lost

# ---- values and advantages (DualGAE and the dual critic)
STATE_VALUE_EXT = "state_value_ext"
STATE_VALUE_INT = "state_value_int"
STATE_VALUE = "state_value"  #: ``[V_ext, V_int]``, what ClipPPOLoss regresses onto value_target
ADVANTAGE = "advantage"  #: A_e + beta * A_i
ADVANTAGE_EXT = "advantage_ext"
ADVANTAGE_INT = "advantage_int"
VALUE_TARGET = "value_target"  #: ``[ext, int]``
VALUE_TARGET_EXT = "value_target_ext"
VALUE_TARGET_INT = "value_target_int"

#: keys TorchRL's own modules write by default that this package writes too
#: (``RNDTransform``: intrinsic_reward; GAE and the PPO losses: advantage,
#: value_target, state_value)
TORCHRL_DEFAULTS = frozenset({INTRINSIC_REWARD, ADVANTAGE, VALUE_TARGET, STATE_VALUE, REWARD})


def one_key(keys: Sequence[NestedKey] | None, default: NestedKey, what: str, cls: str) -> list[NestedKey]:
    """``keys`` as a one-entry list (``[default]`` when ``None``), or an error naming ``cls`` and ``what``."""
    if keys is None:
        return [default]
    keys = list(keys)
    if len(keys) != 1:
        raise ValueError(f"{cls} takes exactly one {what}, got {keys}")
    return keys


__all__ = [name for name in dir() if name.isupper()] + ["one_key"]
