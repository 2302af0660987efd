"""Env transforms, the resettable premise's memory and snapshots, and env factories."""

from .frames import AreaResize
from .memory import EnvSnapshot, NoveltyMemory, ResetToNovelState
from .intrinsic import IntrinsicRewardNorm, NoveltyTransform, replace_nonfinite_novelty
from .return_norm import IntrinsicReturnNorm
from .snapshot import SnapshotError, restore, snapshot

__all__ = [
    "AreaResize", "EnvSnapshot", "IntrinsicReturnNorm", "IntrinsicRewardNorm", "NoveltyMemory", "NoveltyTransform", "ResetToNovelState",
    "SnapshotError", "replace_nonfinite_novelty", "restore", "snapshot",
]
