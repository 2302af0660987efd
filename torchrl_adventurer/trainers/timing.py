"""Wall time per phase of a training iteration: where a batch's seconds go."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["PHASES", "PhaseTimer"]

#: the phases :class:`~torchrl_adventurer.trainers.AdventurerTrainer` times, in the order they run
PHASES = (
    "collect",  # waiting for the collector's next batch: env steps, the policy's forward, in-env transforms
    "metrics",  # the exploration metrics of the batch
    "score",  # the estimator's novelty of the visited states (when the envs did not score them)
    "episodic",  # E3B's episodic bonus and its combination with the global novelty
    "normalise",  # the intrinsic-reward normaliser
    "gae",  # DualGAE: both critics' values and advantages
    "ppo",  # the PPO epochs
    "estimator",  # the estimator's update and its diagnostics
    "embedding",  # E3B's inverse-dynamics embedding's update
    "sync",  # the weight sync to the collector
)


class PhaseTimer:
    """Sums wall time per named phase until :meth:`pop`, which returns it as
    ``time/<phase>_s`` logs (seconds this batch; phases that did not run are
    left out) and starts again.

    >>> timer = PhaseTimer()
    >>> with timer("ppo"):
    ...     pass
    >>> list(timer.pop())
    ['time/ppo_s']
    >>> timer.pop()
    {}
    """

    def __init__(self):
        self._seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, phase: str) -> Iterator[None]:
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}; the phases are {', '.join(PHASES)}")
        start = time.perf_counter()
        try:
            yield
        finally:
            self.add(phase, time.perf_counter() - start)

    def add(self, phase: str, seconds: float) -> None:
        """Count ``seconds`` to ``phase`` (time measured elsewhere, e.g. the wait for a batch)."""
        self._seconds[phase] = self._seconds.get(phase, 0.0) + seconds

    def pop(self) -> dict[str, float]:
        out = {f"time/{phase}_s": s for phase, s in self._seconds.items()}
        self._seconds = {}
        return out
