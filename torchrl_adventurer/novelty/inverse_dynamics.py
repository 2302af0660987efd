"""E3B's embedding: an encoder trained by inverse dynamics (Henaff et al. 2022, arXiv 2210.05805, Sec. 3.2).

The episodic bonus measures an episode's states in an embedding ``phi``; E3B
learns ``phi`` so that it keeps what the agent's actions control and drops
what they do not (noise, distractors): a head ``g`` predicts the action
``a_t`` from ``(phi(s_t), phi(s_{t+1}))`` and ``phi`` trains with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Categorical, OneHot, TensorSpec
from torchrl.objectives import LossModule

from .. import keys as K
from .base import RunningObsNorm, prepare_observations
from .networks import conv_out_dim, conv_trunk, lrelu, mlp

__all__ = ["InverseDynamicsEmbedding", "InverseDynamicsLoss"]


class InverseDynamicsEmbedding(nn.Module):
    """``phi(s)``, trained by predicting the action between two states (E3B, Henaff et al. 2022).

    ``forward(obs)`` is ``phi``: ``[*batch, *observation_shape] -> [N, latent_dim]``,
    the callable :class:`~torchrl_adventurer.envs.EpisodicNovelty` embeds with.
    :meth:`loss` is the inverse-dynamics loss on transitions ``(s, a, s')``:
    cross-entropy of ``g(phi(s), phi(s'))`` against the action for discrete
    actions (a ``Categorical`` or ``OneHot`` spec), the squared error for
    continuous ones. Its optimiser lives outside, as the estimators' do
    (:class:`InverseDynamicsLoss` is the ``LossModule``).

    Inputs: ``uint8`` frames are scaled to ``[0, 1]``; vector observations are
    normalised per feature by running statistics (:class:`~torchrl_adventurer.novelty.RunningObsNorm`,
    updated by :meth:`update_normalizer`).

    Args:
        observation_shape: ``(D,)`` (MLPs) or ``(C, H, W)`` (a conv trunk).
        action_spec: the env's action spec: ``Categorical`` / ``OneHot``
            (discrete) or a bounded or unbounded box (continuous).

    Keyword Args:
        latent_dim: ``phi``'s width. Default: 64.
        hidden: MLP and head width. Default: 256.
        channels: conv widths for frames. Default: (16, 32, 32).

    Examples:
        >>> from torchrl.data import Categorical
        >>> phi = InverseDynamicsEmbedding((4,), Categorical(3), latent_dim=8, hidden=16)
        >>> obs, nxt = torch.randn(5, 4), torch.randn(5, 4)
        >>> phi(obs).shape
        torch.Size([5, 8])
        >>> phi.loss(obs, torch.tensor([0, 1, 2, 0, 1]), nxt)["loss_inverse_dynamics"].shape
        torch.Size([])
    """

    def __init__(
        self,
        observation_shape: Sequence[int],
        action_spec: TensorSpec,
        *,
        latent_dim: int = 64,
        hidden: int = 256,
        channels: Sequence[int] = (16, 32, 32),
    ):
        super().__init__()
        shape = tuple(int(s) for s in observation_shape)
        if len(shape) not in (1, 3) or any(s <= 0 for s in shape):
            raise ValueError(f"observation_shape must be (D,) for vectors or (C, H, W) for images, got {shape}")
        if latent_dim <= 0 or hidden <= 0:
            raise ValueError(f"latent_dim and hidden must be positive, got {latent_dim} and {hidden}")
        self.observation_shape = shape
        self.discrete = isinstance(action_spec, (Categorical, OneHot))
        self.one_hot = isinstance(action_spec, OneHot)
        if self.discrete:
            self.num_actions = int(action_spec.space.n)
            out = self.num_actions
        else:
            if not action_spec.shape or not action_spec.dtype.is_floating_point:
                raise TypeError(
                    "InverseDynamicsEmbedding takes a Categorical / OneHot action spec (discrete) or a float box "
                    f"(continuous), got {type(action_spec).__name__} of dtype {action_spec.dtype}"
                )
            self.num_actions = None
            self.action_dim = out = int(action_spec.shape[-1])
        if len(shape) == 3:
            self.encoder = nn.Sequential(
                conv_trunk(shape[0], channels, hw=shape[1:], act=lrelu),
                nn.Linear(conv_out_dim(shape, channels), latent_dim),
            )
            self.obs_norm = None
        else:
            self.encoder = mlp([shape[0], hidden, hidden, latent_dim], act=lrelu)
            self.obs_norm = RunningObsNorm(shape)
        self.head = mlp([2 * latent_dim, hidden, out], act=nn.ReLU)
        self.latent_dim = latent_dim

    def preprocess(self, obs: torch.Tensor, *, normalize: bool = True) -> torch.Tensor:
        """Validate, scale uint8 to [0, 1], flatten the batch dims, normalise vectors."""
        norm = self.obs_norm if normalize else None
        return prepare_observations(obs, self.observation_shape, owner=type(self).__name__, norm=norm)

    @torch.no_grad()
    def update_normalizer(self, obs: torch.Tensor) -> None:
        if self.obs_norm is not None:
            self.obs_norm.update(self.preprocess(obs, normalize=False))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.encoder(self.preprocess(obs))

    def _targets(self, action: torch.Tensor, n: int) -> torch.Tensor:
        if self.discrete:
            width = self.num_actions if self.one_hot else 1
            if action.numel() != n * width or (not self.one_hot and action.is_floating_point()):
                raise ValueError(
                    f"InverseDynamicsEmbedding expects {n} action indices (or one-hot rows of "
                    f"{self.num_actions}), got shape {tuple(action.shape)} of dtype {action.dtype}"
                )
            idx = (action.reshape(n, -1).argmax(-1) if self.one_hot else action.reshape(n)).long()
            if n and (int(idx.min()) < 0 or int(idx.max()) >= self.num_actions):
                raise ValueError(
                    f"InverseDynamicsEmbedding got action indices in [{int(idx.min())}, {int(idx.max())}], outside "
                    f"the spec's {self.num_actions} actions"
                )
            return idx
        if action.numel() != n * self.action_dim:
            raise ValueError(
                f"InverseDynamicsEmbedding expects {n} actions of {self.action_dim} dims, "
                f"got shape {tuple(action.shape)}"
            )
        return action.reshape(n, self.action_dim).float()

    def loss(
        self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, *, reduction: str = "mean"
    ) -> TensorDict:
        """The inverse-dynamics loss of transitions ``(obs, action, next_obs)``,
        ``{"loss_inverse_dynamics": scalar}``; also returns ``accuracy`` (discrete) detached."""
        phi, phi_next = self(obs), self(next_obs)
        n = phi.shape[0]
        if phi_next.shape[0] != n:
            raise ValueError(f"obs and next_obs hold {n} and {phi_next.shape[0]} observations: give transitions")
        pred = self.head(torch.cat([phi, phi_next], -1))
        target = self._targets(action, n)
        if self.discrete:
            per = F.cross_entropy(pred, target, reduction="none")
            extra = {"accuracy": (pred.argmax(-1) == target).float().mean().detach()}
        else:
            per, extra = (pred - target).pow(2).mean(-1), {}
        value = per.mean() if reduction == "mean" else per.sum()
        return TensorDict({"loss_inverse_dynamics": value, **extra}, batch_size=[])


class InverseDynamicsLoss(LossModule):
    """:class:`InverseDynamicsEmbedding`'s training loss as a TorchRL ``LossModule``.

    Reads the observation, the action and the next observation of each
    transition; writes ``loss_inverse_dynamics`` (and ``accuracy`` for
    discrete actions, detached). The embedding is shared, not copied: the
    loss trains the module :class:`~torchrl_adventurer.envs.EpisodicNovelty`
    embeds with.

    Args:
        embedding: the embedding to train.

    Keyword Args:
        reduction: ``"mean"`` (default) or ``"sum"`` over the transitions.

    Examples:
        >>> from torchrl.data import Categorical
        >>> loss = InverseDynamicsLoss(InverseDynamicsEmbedding((4,), Categorical(3), latent_dim=8, hidden=16))
        >>> td = TensorDict({"observation": torch.randn(6, 4), "action": torch.randint(3, (6,)),
        ...     "next": {"observation": torch.randn(6, 4)}}, [6])
        >>> loss(td)["loss_inverse_dynamics"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """The tensordict keys the loss reads.

        Attributes:
            observation (NestedKey): the state a transition starts from. Default: ``"observation"``.
            action (NestedKey): the action taken. Default: ``"action"``.
            next_observation (NestedKey): the state it led to. Default: ``("next", "observation")``.
        """

        observation: NestedKey = K.OBSERVATION
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", K.OBSERVATION)

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_inverse_dynamics"]

    def __init__(self, embedding: InverseDynamicsEmbedding, *, reduction: Literal["mean", "sum"] = "mean"):
        if not isinstance(embedding, InverseDynamicsEmbedding):
            raise TypeError(f"InverseDynamicsLoss needs an InverseDynamicsEmbedding, got {type(embedding).__name__}")
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
        super().__init__()
        self.embedding = embedding
        self.reduction = reduction

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.observation, k.action, k.next_observation]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        values = []
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"InverseDynamicsLoss found no {key!r} in the tensordict: point it at the transitions with "
                    "loss.set_keys(observation=..., action=..., next_observation=...)"
                )
            values.append(value)
        obs, action, next_obs = values
        return self.embedding.loss(obs, action, next_obs, reduction=self.reduction)
