"""Env transforms and env factories."""

from .novelty import IntrinsicRewardNorm, NoveltyTransform
from .return_norm import IntrinsicReturnNorm

__all__ = ["IntrinsicReturnNorm", "IntrinsicRewardNorm", "NoveltyTransform"]
