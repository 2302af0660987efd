"""Actor and dual critic for the paper's tasks (``make_models``)."""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Composite
from torchrl.modules import ActorValueOperator, ProbabilisticActor, TanhNormal
from torch.distributions import Categorical

from .modules import make_dual_critic

__all__ = ["ActorCritic", "make_models", "AtariTrunk"]


class AtariTrunk(nn.Module):
    """Nature-DQN conv trunk on a uint8 ``[4, 84, 84]`` stack (scaled by 1/255 here), channels-last."""

    def __init__(self, in_ch: int = 4, out: int = 512):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_ch, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, 1), nn.ReLU(), nn.Flatten(), nn.Linear(3136, out), nn.ReLU(),
        )
        # channels-last (NHWC) convs: about 1.3x faster forward + backward on CPU (batch 512, profiled)
        self.net.to(memory_format=torch.channels_last)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        batch = pixels.shape[:-3]
        x = pixels.reshape(-1, *pixels.shape[-3:]).float().div_(255.0)
        return self.net(x.contiguous(memory_format=torch.channels_last)).reshape(*batch, -1)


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


def make_models(observation_spec: Composite, action_spec, *, atari: bool, hidden: int = 256) -> ActorCritic:
    """Returns ``ActorCritic(actor, critic, loss_critic)``. The critic writes
    ``state_value_ext``, ``state_value_int`` and ``state_value`` (both, for ``ClipPPOLoss``).

    Atari: a shared Nature-CNN trunk (``ActorValueOperator``), categorical policy.
    Robotics: separate tanh MLPs, a TanhNormal policy over the [-1, 1] actions.

        >>> from torchrl.objectives import ClipPPOLoss
        >>> from torchrl_adventurer.envs.factory import make_env
        >>> env = make_env("montezuma")
        >>> models = make_models(env.observation_spec, env.action_spec, atari=True)
        >>> loss_fn = ClipPPOLoss(models.actor, models.loss_critic)
    """
    if atari:
        n_actions = int(action_spec.space.n)
        common = TensorDictModule(AtariTrunk(observation_spec["pixels"].shape[-3]), in_keys=["pixels"], out_keys=["hidden"])
        policy_head = TensorDictModule(_orthogonal(nn.Linear(512, n_actions), 0.01), in_keys=["hidden"], out_keys=["logits"])
        value_head = make_dual_critic(_orthogonal(nn.Linear(512, 2), 1.0), in_keys=["hidden"])
        policy = ProbabilisticActor(policy_head, in_keys=["logits"], spec=action_spec, distribution_class=Categorical, return_log_prob=True)
        avo = ActorValueOperator(common, policy, value_head)
        return ActorCritic(avo.get_policy_operator(), avo.get_value_operator(), value_head)
    obs_dim = observation_spec["observation"].shape[-1]
    act_dim = action_spec.shape[-1]
    actor_net = nn.Sequential(
        nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
        _orthogonal(nn.Linear(hidden, 2 * act_dim), 0.01), NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=action_spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high}, return_log_prob=True,
    )
    critic_net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), _orthogonal(nn.Linear(hidden, 2), 1.0))
    critic = make_dual_critic(critic_net, in_keys=["observation"])
    return ActorCritic(actor, critic, critic)
