"""Env transforms and env factories."""

from .novelty import IntrinsicRewardNorm, NoveltyTransform

__all__ = ["IntrinsicRewardNorm", "NoveltyTransform"]
