"""Policy / critic building blocks shared by the recipes."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

__all__ = ["DualValueHead", "make_dual_critic"]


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
    return TensorDictModule(DualValueHead(net), in_keys=list(in_keys), out_keys=["state_value_ext", "state_value_int", "state_value"])
