"""The PPO update of a collected batch (CleanRL's loop over TorchRL's ``ClipPPOLoss``)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["minibatch_update", "ppo_update"]

#: the loss's diagnostics worth logging, beside its loss terms
PPO_LOGS = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction")


def ppo_update(
    loss_fn, optim: torch.optim.Optimizer, batch: TensorDictBase, *, epochs: int, minibatches: int, max_grad_norm: float
) -> dict[str, float]:
    """``epochs`` passes over ``batch`` (its advantage already written, e.g. by
    :class:`~torchrl_adventurer.objectives.DualGAE` on the ``[num_envs, T]``
    batch): :func:`minibatch_update` of TorchRL's ``ClipPPOLoss``. Returns the
    last minibatch's :data:`PPO_LOGS` as floats."""
    return minibatch_update(
        loss_fn, optim, batch, epochs=epochs, minibatches=minibatches, max_grad_norm=max_grad_norm, logs=PPO_LOGS
    )


def minibatch_update(
    loss_fn,
    optim: torch.optim.Optimizer,
    batch: TensorDictBase,
    *,
    epochs: int,
    minibatches: int,
    max_grad_norm: float,
    logs: tuple[str, ...],
) -> dict[str, float]:
    """``epochs`` passes over ``batch`` in ``minibatches`` shuffled minibatches,
    each a step on the sum of ``loss_fn``'s ``loss_*`` terms (a TorchRL
    ``LossModule``), gradients clipped to ``max_grad_norm``. Returns the last
    minibatch's ``logs`` entries as floats."""
    flat = batch.reshape(-1)
    size = flat.shape[0] // minibatches
    if size == 0:
        raise ValueError(f"a batch of {flat.shape[0]} cannot split into {minibatches} minibatches")
    params = [p for g in optim.param_groups for p in g["params"]]
    for _ in range(epochs):
        for idx in torch.randperm(flat.shape[0], device=flat.device).split(size):
            loss = loss_fn(flat[idx])
            total = sum(v for k, v in loss.items() if k.startswith("loss_"))
            optim.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optim.step()
    return {k: float(loss[k].detach()) for k in logs if k in loss.keys()}
