"""Env transforms, the resettable premise's memory and snapshots, and env factories."""

from .memory import NoveltyMemory, ResetToNovelState
from .novelty import IntrinsicRewardNorm, NoveltyTransform
from .return_norm import IntrinsicReturnNorm
from .snapshot import SnapshotError, restore, snapshot

__all__ = [
    "IntrinsicReturnNorm", "IntrinsicRewardNorm", "NoveltyMemory", "NoveltyTransform", "ResetToNovelState",
    "SnapshotError", "restore", "snapshot",
]
