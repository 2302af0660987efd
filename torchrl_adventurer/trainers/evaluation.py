"""Evaluation episodes of a policy during training."""

from __future__ import annotations

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["evaluate_policy"]


@torch.no_grad()
def evaluate_policy(actor, env: EnvBase, *, max_steps: int = 1000) -> dict[str, float]:
    """One episode of the deterministic policy (mode of the action distribution),
    capped at ``max_steps``: ``eval/episode_return``, ``eval/episode_length``
    and, where the env reports it, ``eval/success``."""
    device = next(actor.parameters()).device
    if device.type != "cpu":  # a GPU policy acting in a CPU env: observations over, actions back
        policy, actor = actor, lambda td: policy(td.to(device)).to(env.device)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(max_steps, actor, break_when_any_done=True)
    nxt = td.get("next")
    out = {"eval/episode_return": float(nxt.get("reward").sum()), "eval/episode_length": float(td.shape[-1])}
    if "is_success" in nxt.keys():
        out["eval/success"] = float(nxt.get("is_success")[-1].float().max())
    return out
