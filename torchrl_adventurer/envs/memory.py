"""The novelty memory and the reset-to-novel-state transform (Appendix A of Liu & Liu)."""

from __future__ import annotations

import heapq
import itertools
import random
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from torchrl.data.tensor_specs import Binary, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from .snapshot import restore, snapshot, snapshot_wrapper

__all__ = ["NoveltyMemory", "ResetToNovelState"]


class NoveltyMemory:
    """The K most novel states of the current epoch, and those of the previous one.

    A state enters the current memory while it holds fewer than K states, or
    when it is more novel than the least novel one kept (which it replaces; a
    min-heap keeps this O(log K)). :meth:`rotate`, at each epoch boundary, makes
    the current memory the previous one and starts an empty current one.
    :meth:`sample` draws from the previous epoch's memory, uniformly or with
    probability proportional to novelty (shifted to be positive).

    Memory use is bounded by ``2 * capacity`` snapshots. A snapshot costs about
    30 KB for an Atari env (the 4 x 84 x 84 uint8 frame stack, 28 KB, plus the
    ALE state, a few KB) and under 1 KB for FetchPickAndPlace (qpos, qvel,
    mocap, goal), so the default K = 64 keeps under 4 MB per worker on Atari.

    Args:
        capacity: K.

    Keyword Args:
        weighting: ``"uniform"`` or ``"novelty"``. Default: ``"uniform"``.
        epoch_length: if set, :meth:`tick` rotates after this many steps
            (e.g. the steps of one collector batch of a worker); else rotate
            explicitly.
        seed: seed of the sampling RNG.

    Examples:
        >>> mem = NoveltyMemory(2)
        >>> for b, s in [(0.1, "a"), (0.5, "b"), (0.3, "c")]:
        ...     _ = mem.add(b, s)
        >>> sorted(s for _, s in mem.current_items())
        ['b', 'c']
        >>> mem.rotate(); mem.sample()[0] in ("b", "c")
        True
    """

    def __init__(self, capacity: int, *, weighting: Literal["uniform", "novelty"] = "uniform", epoch_length: int | None = None, seed: int | None = None):
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        if weighting not in ("uniform", "novelty"):
            raise ValueError(f"weighting must be 'uniform' or 'novelty', got {weighting!r}")
        if epoch_length is not None and epoch_length <= 0:
            raise ValueError(f"epoch_length must be positive or None, got {epoch_length}")
        self.capacity = capacity
        self.weighting = weighting
        self.epoch_length = epoch_length
        self._rng = random.Random(seed)
        self._counter = itertools.count()
        self._current: list[tuple[float, int, Any]] = []
        self._previous: list[tuple[float, Any]] = []
        self._stats = (0.0, 0.0, 0.0)
        self._steps = 0
        self.epochs = 0

    def __len__(self) -> int:
        return len(self._current)

    @property
    def previous_size(self) -> int:
        return len(self._previous)

    def would_enter(self, novelty: float) -> bool:
        return len(self._current) < self.capacity or novelty > self._current[0][0]

    def add(self, novelty: float, state: Any) -> bool:
        """Offer a state; returns whether it was kept."""
        novelty = float(novelty)
        if novelty != novelty:  # NaN
            raise ValueError("NoveltyMemory got a NaN novelty")
        if not self.would_enter(novelty):
            return False
        item = (novelty, next(self._counter), state)
        if len(self._current) < self.capacity:
            heapq.heappush(self._current, item)
        else:
            heapq.heapreplace(self._current, item)
        return True

    def current_items(self) -> list[tuple[float, Any]]:
        return [(b, s) for b, _, s in sorted(self._current, reverse=True)]

    def previous_items(self) -> list[tuple[float, Any]]:
        return list(self._previous)

    def rotate(self) -> None:
        self._previous = self.current_items()
        bs = [b for b, _ in self._previous]
        self._stats = (min(bs), sum(bs) / len(bs), max(bs)) if bs else (0.0, 0.0, 0.0)
        self._current = []
        self._steps = 0
        self.epochs += 1

    def tick(self, n: int = 1) -> None:
        self._steps += n
        if self.epoch_length is not None and self._steps >= self.epoch_length:
            self.rotate()

    def sample(self) -> tuple[Any, float]:
        """``(state, novelty)`` from the previous epoch's memory."""
        if not self._previous:
            raise IndexError("the previous epoch's memory is empty")
        if self.weighting == "uniform":
            b, s = self._rng.choice(self._previous)
        else:
            lo = min(b for b, _ in self._previous)
            weights = [b - lo + 1e-6 for b, _ in self._previous]
            b, s = self._rng.choices(self._previous, weights=weights, k=1)[0]
        return s, b

    def stats(self) -> tuple[float, float, float]:
        """min / mean / max novelty of the previous epoch's memory (zeros when empty;
        computed at :meth:`rotate`, since the envs read it every step)."""
        return self._stats


class ResetToNovelState(Transform):
    """Start episodes from novel states of the previous epoch (the resettable premise).

    Goes on a single (unbatched) env built by
    :func:`~torchrl_adventurer.envs.factory.make_single_env`, after a
    :class:`~torchrl_adventurer.envs.NoveltyTransform`; several such envs (the
    sub-envs of a ``SerialEnv``, in a collector worker) may share one memory.

    * ``_step``: offers the new state with its novelty to the memory, and takes
      the snapshot only when it enters; counts a step for the memory's epoch.
    * ``_reset``: once the previous epoch's memory is non-empty, restores a
      sampled state (with probability ``probability``) instead of the env's
      initial state, and writes that state's stored novelty; in the first epoch
      it is a plain reset.

    Writes ``reset_from_memory`` (bool, whether the running episode started
    from memory) and ``memory_novelty`` (min / mean / max novelty of the
    previous epoch's memory).

    Args:
        memory: the :class:`NoveltyMemory`.

    Keyword Args:
        novelty_key: where the novelty of the new state is. Default: ``"novelty"``.
        probability: chance that a reset uses the memory. Default: 1.0.
    """

    def __init__(self, memory: NoveltyMemory, *, novelty_key: str = "novelty", probability: float = 1.0):
        super().__init__(in_keys=[novelty_key], out_keys=["reset_from_memory", "memory_novelty"])
        if not isinstance(memory, NoveltyMemory):
            raise TypeError(f"ResetToNovelState needs a NoveltyMemory, got {type(memory).__name__}")
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability must lie in [0, 1], got {probability}")
        self.memory = memory
        self.probability = probability
        self._from_memory = False
        self._rng = random.Random(memory._rng.random())

    def _validate(self, env) -> None:
        base = getattr(env, "base_env", env)
        if getattr(base, "batch_size", torch.Size([])) != torch.Size([]):
            raise ValueError("ResetToNovelState goes on a single (unbatched) env: put it inside each sub-env of a SerialEnv")
        snapshot_wrapper(base)  # raises SnapshotError when the env is built, not mid-run

    def set_container(self, container) -> None:
        super().set_container(container)
        if isinstance(container, EnvBase):  # inside a Compose, the specs check below does it
            self._validate(container)

    def _base(self):
        env = self.parent
        return env.base_env

    def _flags(self, td: TensorDictBase) -> None:
        td.set("reset_from_memory", torch.tensor([self._from_memory]))
        td.set("memory_novelty", torch.tensor(self.memory.stats(), dtype=torch.float32))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        b = float(next_tensordict.get(self.in_keys[0]).reshape(-1)[0])
        if self.memory.would_enter(b):
            self.memory.add(b, snapshot(self._base()))
        self.memory.tick()
        self._flags(next_tensordict)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._from_memory = False
        if self.memory.previous_size and self._rng.random() < self.probability:
            state, b = self.memory.sample()
            tensordict_reset.update(restore(self._base(), state))
            tensordict_reset.set(self.in_keys[0], torch.full_like(tensordict_reset.get(self.in_keys[0]), b))
            self._from_memory = True
        self._flags(tensordict_reset)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.parent is not None:
            self._validate(self.parent)
        observation_spec["reset_from_memory"] = Binary(n=1, shape=(1,), dtype=torch.bool)
        observation_spec["memory_novelty"] = Unbounded(shape=(3,), dtype=torch.float32)
        return observation_spec
