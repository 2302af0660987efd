"""Novelty-evaluation helpers: random-play frame sets and AUROC.

The paper validations (Sec. 5.1) and the tests use these, with any
:class:`~torchrl_adventurer.novelty.NoveltyEstimator`.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["auroc", "random_play_frames"]


def auroc(familiar: torch.Tensor, novel: torch.Tensor) -> float:
    """Probability that a ``novel`` score exceeds a ``familiar`` one (ties count half).

    1.0: the scores separate the sets perfectly; 0.5: chance.

    >>> auroc(torch.tensor([0.0, 1.0]), torch.tensor([2.0, 3.0]))
    1.0
    >>> auroc(torch.tensor([1.0, 1.0]), torch.tensor([1.0]))
    0.5
    """
    a = torch.as_tensor(familiar, dtype=torch.float64).reshape(-1)
    b = torch.as_tensor(novel, dtype=torch.float64).reshape(-1)
    if a.numel() == 0 or b.numel() == 0:
        raise ValueError("auroc needs two non-empty score sets")
    if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
        raise ValueError("auroc got non-finite scores")
    greater = (b[:, None] > a[None, :]).double().sum()
    ties = (b[:, None] == a[None, :]).double().sum()
    return float((greater + 0.5 * ties) / (a.numel() * b.numel()))


def random_play_frames(game: str, n: int, *, seed: int = 0, newest_only: bool = True, sticky_prob: float = 0.25) -> torch.Tensor:
    """``n`` preprocessed frames of uniform-random play, uint8 ``[n, 1, 84, 84]``
    (``newest_only``) or full stacks ``[n, 4, 84, 84]``."""
    from .envs.atari import make_atari_gym

    env = make_atari_gym(game, sticky_prob=sticky_prob)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    out = np.empty((n, *obs["pixels"].shape), np.uint8)
    for i in range(n):
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        out[i] = obs["pixels"]
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    frames = torch.from_numpy(out)
    return frames[:, -1:] if newest_only else frames
