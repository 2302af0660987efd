"""Actor and dual critic for the paper's tasks (``make_models``), the dual value head they use, and
:class:`ExploreFromMemory`, the policy that plays the resettable premise's memory episodes at random."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torch.distributions import Categorical
from torchrl.data import Composite, OneHot
from torchrl.modules import ActorValueOperator, OneHotCategorical, ProbabilisticActor, TanhNormal

from . import keys as K
from .novelty.base import RunningObsNorm, autocast_dtype
from .novelty.networks import conv_layers, conv_shapes

__all__ = [
    "ActorCritic",
    "DualValueHead",
    "ExploreFromMemory",
    "ImageTrunk",
    "make_dual_critic",
    "make_models",
    "observation_norms",
]


class DualValueHead(nn.Module):
    """Splits a network's 2-wide output into (V_ext, V_int, [V_ext, V_int]).

    The third output is the concatenation that TorchRL's ``ClipPPOLoss``
    regresses onto ``value_target`` (see :class:`~torchrl_adventurer.objectives.DualGAE`),
    so one critic loss covers both heads.
    """

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        v = self.net(*inputs)
        if v.shape[-1] != 2:
            raise ValueError(f"DualValueHead needs a network with 2 outputs (ext, int), got last dim {v.shape[-1]}")
        return v[..., :1], v[..., 1:], v


def make_dual_critic(net: nn.Module, in_keys: Sequence[NestedKey]) -> TensorDictModule:
    """``TensorDictModule`` writing ``state_value_ext``, ``state_value_int`` and ``state_value``.

    >>> from tensordict import TensorDict
    >>> critic = make_dual_critic(nn.Linear(3, 2), ["observation"])
    >>> sorted(critic(TensorDict({"observation": torch.zeros(4, 3)}, [4])).keys())
    ['observation', 'state_value', 'state_value_ext', 'state_value_int']
    """
    return TensorDictModule(
        DualValueHead(net), in_keys=list(in_keys), out_keys=["state_value_ext", "state_value_int", "state_value"]
    )


class ImageTrunk(nn.Module):
    """Nature-DQN conv trunk on a ``[C, H, W]`` image, uint8 (scaled by 1/255 here) or float in [0, 1], channels-last.

    The three conv layers are sized from the image (``conv_layers``): Mnih et
    al.'s 8/4, 4/2, 3/1 from 36 px up (84 x 84 Atari), 4/2, 4/2, 3/1 for 18-35 px
    (MiniGrid's 28 x 28 egocentric view), then a linear layer to ``out``.
    ``channels=None`` picks Mnih et al.'s (32, 64, 64) from 36 px up and half of
    it below, with ``out`` halved too: a 7 x 7-cell view holds far less than an
    Atari frame, and the half-width trunk let the MiniGrid recipe run faster.

    ``compute_dtype=torch.bfloat16`` runs the convs and the linear layer under
    ``torch.autocast`` (weights and gradients stay float32) and returns float32
    features, so the heads, log-probabilities and values downstream are float32
    as before; on a CPU with AVX-512 BF16 a training step of the Atari trunk
    on 256 frames is about 2.2x faster. ``None``: float32 throughout.

        >>> trunk = ImageTrunk((4, 84, 84), compute_dtype=torch.bfloat16)
        >>> trunk(torch.zeros(2, 4, 84, 84, dtype=torch.uint8)).dtype
        torch.float32
    """

    def __init__(
        self,
        in_shape: tuple[int, int, int] = (4, 84, 84),
        out: int | None = None,
        channels: tuple[int, int, int] | None = None,
        compute_dtype: torch.dtype | None = None,
    ):
        super().__init__()
        self.compute_dtype = autocast_dtype(compute_dtype)
        c, h, w = in_shape
        small = min(h, w) < 36
        channels = channels or ((16, 32, 32) if small else (32, 64, 64))
        out = out or (256 if small else 512)
        self.out_features = out
        layers, ch = [], c
        for width, (k, s) in zip(channels, conv_layers((h, w))):
            layers += [nn.Conv2d(ch, width, k, s), nn.ReLU()]
            ch = width
        fh, fw = conv_shapes((h, w))[-1]
        self.net = nn.Sequential(*layers, nn.Flatten(), nn.Linear(channels[-1] * fh * fw, out), nn.ReLU())
        # channels-last (NHWC) convs: about 1.3x faster forward + backward on CPU (batch 512, profiled)
        self.net.to(memory_format=torch.channels_last)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        batch = pixels.shape[:-3]
        x = pixels.reshape(-1, *pixels.shape[-3:]).float()
        if pixels.dtype == torch.uint8:  # float frames (ToTensorImage's) are in [0, 1] already
            x = x.div_(255.0)
        x = x.contiguous(memory_format=torch.channels_last)
        if self.compute_dtype is None:
            return self.net(x).reshape(*batch, -1)
        with torch.autocast(x.device.type, dtype=self.compute_dtype):
            y = self.net(x)
        return y.float().reshape(*batch, -1)


def _orthogonal(module: nn.Module, gain: float) -> nn.Module:
    nn.init.orthogonal_(module.weight, gain)
    nn.init.zeros_(module.bias)
    return module


class ActorCritic(NamedTuple):
    """What :func:`make_models` returns.

    ``critic`` maps observations to values (for :class:`~torchrl_adventurer.objectives.DualGAE`);
    ``loss_critic`` is the part of it that ``ClipPPOLoss`` should run. With a
    shared trunk that is the value head alone: the loss runs the actor first,
    which writes the trunk's ``hidden`` features into the minibatch, and the
    critic loss backpropagates through them, so the trunk runs once per
    minibatch instead of twice (TorchRL's ``PPOLoss`` documents this pattern).
    """

    actor: ProbabilisticActor
    critic: TensorDictModuleBase
    loss_critic: TensorDictModuleBase


def make_models(
    observation_spec: Composite,
    action_spec,
    *,
    image_key: NestedKey | None = None,
    hidden: int = 256,
    obs_norm: bool = False,
    policy_scale: str = "state",
    compute_dtype: torch.dtype | None = None,
) -> ActorCritic:
    """Returns ``ActorCritic(actor, critic, loss_critic)``. The critic writes
    ``state_value_ext``, ``state_value_int`` and ``state_value`` (both, for ``ClipPPOLoss``).

    ``image_key`` set (Atari, MiniGrid: ``"pixels"``): a shared conv trunk
    (:class:`ImageTrunk`, ``ActorValueOperator``) on that image, a categorical
    policy (one-hot actions for a ``OneHot`` action spec, indices otherwise). ``None`` (robotics): separate tanh MLPs
    on ``"observation"``, a TanhNormal policy over the [-1, 1] actions; with
    ``obs_norm``, both MLPs first normalise the observation per feature by one
    shared :class:`~torchrl_adventurer.novelty.RunningObsNorm` (clipped to
    +-5, as SB3's ``VecNormalize``), whose statistics the trainer folds each
    batch into after its update (:func:`observation_norms` finds it).
    ``policy_scale`` (robotics): ``"state"``, the MLP outputs the TanhNormal's
    scale beside its location (``NormalParamExtractor``); ``"parameter"``, one
    learned log-scale per action dimension that does not depend on the state
    (``AddStateIndependentNormalScale``, starting at scale 1), as
    stable-baselines3's and CleanRL's continuous-control PPO and TorchRL's
    own PPO MuJoCo example hold it.
    ``compute_dtype`` is the conv trunk's (:class:`ImageTrunk`); the MLPs are
    always float32.

        >>> from torchrl.objectives import ClipPPOLoss
        >>> from torchrl_adventurer.envs.factory import make_env
        >>> env = make_env("montezuma")
        >>> models = make_models(env.observation_spec, env.action_spec, image_key="pixels")
        >>> loss_fn = ClipPPOLoss(models.actor, models.loss_critic)
    """
    if image_key is not None:
        n_actions = int(action_spec.space.n)
        shape = tuple(observation_spec[image_key].shape[-3:])
        trunk = ImageTrunk(shape, compute_dtype=compute_dtype)
        common = TensorDictModule(trunk, in_keys=[image_key], out_keys=["hidden"])
        policy_head = TensorDictModule(
            _orthogonal(nn.Linear(trunk.out_features, n_actions), 0.01), in_keys=["hidden"], out_keys=["logits"]
        )
        value_head = make_dual_critic(_orthogonal(nn.Linear(trunk.out_features, 2), 1.0), in_keys=["hidden"])
        # a one-hot action spec (GymEnv's default for Discrete spaces) gets one-hot actions, an index spec indices
        dist = OneHotCategorical if isinstance(action_spec, OneHot) else Categorical
        policy = ProbabilisticActor(
            policy_head, in_keys=["logits"], spec=action_spec, distribution_class=dist, return_log_prob=True
        )
        avo = ActorValueOperator(common, policy, value_head)
        return ActorCritic(avo.get_policy_operator(), avo.get_value_operator(), value_head)
    if policy_scale not in ("state", "parameter"):
        raise ValueError(f"policy_scale={policy_scale!r}: expected 'state' or 'parameter'")
    obs_dim = observation_spec["observation"].shape[-1]
    act_dim = action_spec.shape[-1]
    norm = [RunningObsNorm((obs_dim,), eps=1e-8)] if obs_norm else []  # one instance: actor and critic share it
    # the layers in the order they draw their initial weights: a fixed seed gives the same policy as before
    trunk = [*norm, nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh()]
    if policy_scale == "state":
        head = [_orthogonal(nn.Linear(hidden, 2 * act_dim), 0.01), NormalParamExtractor()]
    else:
        head = [_orthogonal(nn.Linear(hidden, act_dim), 0.01), AddStateIndependentNormalScale(act_dim)]
    actor_net = nn.Sequential(*trunk, *head)
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=True,
    )
    critic_net = nn.Sequential(
        *norm,
        nn.Linear(obs_dim, hidden),
        nn.Tanh(),
        nn.Linear(hidden, hidden),
        nn.Tanh(),
        _orthogonal(nn.Linear(hidden, 2), 1.0),
    )
    critic = make_dual_critic(critic_net, in_keys=["observation"])
    return ActorCritic(actor, critic, critic)


def observation_norms(module: nn.Module) -> list[RunningObsNorm]:
    """The observation normalisers inside ``module`` (``make_models(..., obs_norm=True)``), each once."""
    seen: dict[int, RunningObsNorm] = {}
    for m in module.modules():
        if isinstance(m, RunningObsNorm):
            seen.setdefault(id(m), m)
    return list(seen.values())


class ExploreFromMemory(TensorDictModuleBase):
    """A policy that acts uniformly at random in the episodes that started from the
    resettable premise's memory, and as ``policy`` in the others: Go-Explore's split
    (Ecoffet et al. 2021), where the states returned to are explored by random
    actions while the learned policy trains on the episodes from the env's start.

    It reads ``reset_from_memory`` (written at every step by
    :class:`~torchrl_adventurer.envs.ResetToNovelState`, so it holds for the whole
    episode) and replaces, env by env, the actions ``policy`` wrote with a draw of
    ``action_spec``. The policy's other outputs (its log-probability among them)
    stay those of its own action, so a learner must leave the memory's steps out
    of its update (:class:`~torchrl_adventurer.trainers.AdventurerTrainer` does
    with ``memory_policy=random``).

    Args:
        policy: the learned policy (a ``TensorDictModule``).
        action_spec: the env's ``full_action_spec`` (its batch shape, or none).

    Keyword Args:
        from_memory_key: where the flag is. Default: ``"reset_from_memory"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Categorical, Composite
        >>> spec = Composite(action=Categorical(1000, shape=(2,)), shape=(2,))
        >>> greedy = TensorDictModule(lambda o: torch.zeros(o.shape[:-1], dtype=torch.long), ["obs"], ["action"])
        >>> explore = ExploreFromMemory(greedy, spec)
        >>> td = TensorDict(obs=torch.zeros(2, 3), reset_from_memory=torch.tensor([[False], [True]]), batch_size=[2])
        >>> action = explore(td)["action"]
        >>> int(action[0]), bool(action[1] != 0)  # the policy's own action; a random one (999 times in 1000)
        (0, True)
    """

    def __init__(
        self, policy: TensorDictModuleBase, action_spec: Composite, *, from_memory_key: NestedKey = K.RESET_FROM_MEMORY
    ):
        super().__init__()
        if not isinstance(action_spec, Composite):
            raise TypeError(
                f"ExploreFromMemory draws every action key of the env's full_action_spec (a Composite), got "
                f"{type(action_spec).__name__}: pass env.full_action_spec"
            )
        self.policy, self.action_spec, self.from_memory_key = policy, action_spec, from_memory_key
        self.in_keys = [*policy.in_keys, from_memory_key]
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict):
        flag = tensordict.get(self.from_memory_key, None)
        if flag is None:
            raise KeyError(
                f"ExploreFromMemory reads {self.from_memory_key!r}, which the env does not write: put "
                "ResetToNovelState on the env (the resettable premise), or act with the policy alone"
            )
        tensordict = self.policy(tensordict)
        batch, spec_shape = tensordict.batch_size, self.action_spec.shape
        if len(spec_shape) > len(batch) or tuple(batch[len(batch) - len(spec_shape) :]) != tuple(spec_shape):
            raise ValueError(
                f"the action spec's batch shape {tuple(spec_shape)} is not the end of the tensordict's "
                f"{tuple(batch)}: pass the full_action_spec of the env this policy acts in"
            )
        flag = flag.reshape(batch)
        if not flag.any():
            return tensordict
        draw = self.action_spec.rand(batch[: len(batch) - len(spec_shape)])
        for key in self.action_spec.keys(True, True):
            action = tensordict.get(key)
            mask = flag.reshape(*batch, *[1] * (action.ndim - len(batch)))
            tensordict.set(key, torch.where(mask, draw.get(key).to(action.dtype), action))
        return tensordict
