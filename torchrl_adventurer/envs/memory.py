"""The novelty memory, the env-state transform and the reset-to-novel-state transform (Appendix A of Liu & Liu)."""

from __future__ import annotations

import heapq
import itertools
import math
import random
from collections import deque
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Binary, Composite, Unbounded
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Compose, Transform

from .. import keys as K
from .snapshot import (
    SnapshotError,
    base_env_of,
    decode_state,
    encode_state,
    encoded_size,
    gym_sub_envs,
    restore,
    snapshot,
)

__all__ = ["AdaptiveResetShare", "EnvSnapshot", "NoveltyMemory", "ResetToNovelState"]


class NoveltyMemory:
    """The K most novel states of the current epoch, and those of the previous one.

    A state enters the current memory while it holds fewer than K states, or
    when it is more novel than the least novel one kept (which it replaces; a
    min-heap keeps this O(log K)). :meth:`rotate`, at each epoch boundary, makes
    the current memory the previous one and starts an empty current one.
    :meth:`sample` draws from the previous epoch's memory, uniformly or with
    probability proportional to novelty (shifted to be positive).

    Memory use is bounded by ``2 * capacity`` snapshots (their sizes per env:
    the design page, "The resettable premise").

    Args:
        capacity: K.

    Keyword Args:
        weighting: ``"uniform"`` or ``"novelty"``. Default: ``"uniform"``.
        ranking: what :meth:`priority` ranks a state by: ``"novelty"`` (Appendix
            A), or ``"uniform"``, a draw from this memory's RNG per state, so
            that the memory keeps K states drawn uniformly from those offered
            (the control that tells the estimator's ranking from restoring any
            visited state; the values kept, and :meth:`stats`, are then the
            draws). Default: ``"novelty"``.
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

    def __init__(
        self,
        capacity: int,
        *,
        weighting: Literal["uniform", "novelty"] = "uniform",
        ranking: Literal["novelty", "uniform"] = "novelty",
        epoch_length: int | None = None,
        seed: int | None = None,
    ):
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        if weighting not in ("uniform", "novelty"):
            raise ValueError(f"weighting must be 'uniform' or 'novelty', got {weighting!r}")
        if ranking not in ("novelty", "uniform"):
            raise ValueError(f"ranking must be 'novelty' or 'uniform', got {ranking!r}")
        if ranking == "uniform" and weighting == "novelty":
            raise ValueError(
                "weighting='novelty' samples by the values kept, and ranking='uniform' keeps random draws: "
                "set weighting='uniform'"
            )
        if epoch_length is not None and epoch_length <= 0:
            raise ValueError(f"epoch_length must be positive or None, got {epoch_length}")
        self.capacity = capacity
        self.weighting = weighting
        self.ranking = ranking
        self.epoch_length = epoch_length
        self.seed = seed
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

    def priority(self, novelty: float) -> float:
        """What a state of this novelty is ranked by: the novelty, or (``ranking="uniform"``) a fresh draw."""
        return float(novelty) if self.ranking == "novelty" else self._rng.random()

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

    def state_dict(self) -> dict:
        """Both epochs' states with their novelty, the epoch clock and the
        sampling RNG, for a checkpoint: a resumed run starts its first episodes
        from the memory it had. At most ``2 * capacity`` snapshots (see above
        for their size); :class:`ResetToNovelState` keeps them as uint8
        tensors, so the checkpoint loads with ``weights_only=True``."""
        version, internal, gauss = self._rng.getstate()
        return {
            "current": [[b, st] for b, st in self.current_items()],
            "previous": [[b, st] for b, st in self._previous],
            "steps": self._steps,
            "epochs": self.epochs,
            "rng": list(internal),
            "rng_gauss": gauss,
        }

    def load_state_dict(self, state: dict) -> None:
        self._current, self._counter = [], itertools.count()
        for b, st in state["current"]:
            self.add(b, st)
        self._previous = [(float(b), st) for b, st in state["previous"]][: self.capacity]
        bs = [b for b, _ in self._previous]
        self._stats = (min(bs), sum(bs) / len(bs), max(bs)) if bs else (0.0, 0.0, 0.0)
        self._steps, self.epochs = int(state["steps"]), int(state["epochs"])
        self._rng.setstate((3, tuple(int(x) for x in state["rng"]), state["rng_gauss"]))


class EnvSnapshot(Transform):
    """Carries each env's state in the tensordict, so that an env can be restored
    to a stored state at reset, in this process or in a ``ParallelEnv`` worker.

    Goes first on a TorchRL env over gymnasium (a ``GymEnv`` / ``GymWrapper`` of
    one env, or of a ``SyncVectorEnv``, as :func:`~torchrl_adventurer.envs.factory.make_env`
    builds), where it sees the raw env: every transform after it then sees a
    restored state as it sees any reset, so frame transforms (``ToTensorImage``,
    ``CatFrames``, ``ObservationNorm``, ...) apply to the restored observation.
    In a ``SerialEnv`` or a ``ParallelEnv`` it goes on each sub-env,
    ``ParallelEnv(n, lambda: TransformedEnv(GymEnv(...), EnvSnapshot()))``: the
    state then travels to and from the workers through TorchRL's own buffers.

    Each step and each reset writes ``env_state`` (uint8 ``[*batch, capacity]``,
    :func:`~torchrl_adventurer.envs.snapshot.encode_state` of
    :func:`~torchrl_adventurer.envs.snapshot.snapshot`): the state each env is
    in, an observation, so that batched envs pass it on as they pass pixels. A
    reset whose input holds ``restore=True`` for an env restores that env to
    the input's ``restore_state`` (state keys, as in TorchRL's stateful envs)
    instead of its fresh initial state, as a new episode (the step cap
    restarts; ``restore(..., new_episode=True)``). The two request keys are
    written back empty at every step and reset, as observations as well as
    state keys (as ``TensorDictPrimer`` does), so that a ``SerialEnv`` or
    ``ParallelEnv``, which passes on a sub-env's observation keys only, carries
    them in its rollouts. :class:`ResetToNovelState` writes the requests, and
    drops all three keys from what it passes on; by hand::

        td = env.reset()
        state = td["env_state"].clone()
        ...
        env.reset(td.update({"restore_state": state, "restore": torch.ones(1, dtype=torch.bool)}))

    It costs one snapshot per env per step (this package's Montezuma stack,
    about 43 kB; a raw ALE RGB screen, 115 kB; FetchPickAndPlace, 16 kB), and
    a rollout kept whole stores ``env_state`` and the empty ``restore_state``
    beside each observation: ``capacity`` bytes each per step.
    :class:`ResetToNovelState` drops them before a collector stores anything,
    so the resettable premise costs the snapshots only; this is why it is
    opt-in.

    Keyword Args:
        capacity: bytes reserved per env state, the same in every worker.
            Default: the power of two at or above 1.25 times the first state's
            size (at least 4 kB); a larger state raises a clear error.
        state_key: Default: ``"env_state"``.
        request_key: Default: ``"restore_state"``.
        restore_key: Default: ``"restore"``.
    """

    def __init__(
        self,
        *,
        capacity: int | None = None,
        state_key: NestedKey = K.ENV_STATE,
        request_key: NestedKey = K.RESTORE_STATE,
        restore_key: NestedKey = K.RESTORE,
    ):
        super().__init__(in_keys=[], out_keys=[state_key])
        if capacity is not None and capacity <= 16:
            raise ValueError(f"capacity must hold an encoded state (> 16 bytes), got {capacity}")
        self.capacity = capacity
        self.state_key, self.request_key, self.restore_key = state_key, request_key, restore_key
        self._envs: list | None = None

    def _gym_envs(self) -> list:
        if self._envs is None:
            parent = self.parent
            if parent is None:
                raise RuntimeError("EnvSnapshot is not attached to an env")
            if isinstance(parent, TransformedEnv) and len(_transforms(parent.transform)):
                raise ValueError(
                    f"EnvSnapshot must come first, on the gymnasium-backed env itself, but "
                    f"{', '.join(type(t).__name__ for t in _transforms(parent.transform))} come before it: a restored "
                    "observation would skip them"
                )
            envs = gym_sub_envs(base_env_of(parent))  # raises SnapshotError for envs it cannot reach
            for g in envs:
                snapshot(g)  # raises SnapshotError now, when the env is built, not mid-run
            self._envs = envs
            if self.capacity is None:
                # a power of two: every worker of a ParallelEnv (and its metadata copy) must agree on the
                # width, and their first states differ by a few bytes (ALE's RNG, MiniGrid's objects)
                need = max(4096, int(encoded_size(snapshot(envs[0])) * 1.25))
                self.capacity = 1 << (need - 1).bit_length()
        return self._envs

    def _write_states(self, td) -> None:
        envs = self._gym_envs()
        out = torch.zeros(len(envs), self.capacity, dtype=torch.uint8)
        for i, g in enumerate(envs):
            encode_state(snapshot(g), out[i])
        td.set(self.state_key, out.reshape(*td.batch_size, self.capacity))

    def _empty_request(self, td) -> None:
        # the request keys, empty, as a TensorDictPrimer writes its keys: observations as well as state keys, so
        # that a SerialEnv / ParallelEnv (which passes a sub-env's observation keys only) carries them too
        shape = td.batch_size
        td.set(self.request_key, torch.zeros(*shape, self.capacity, dtype=torch.uint8))
        td.set(self.restore_key, torch.zeros(*shape, 1, dtype=torch.bool))

    def _step(self, tensordict, next_tensordict):
        self._write_states(next_tensordict)
        self._empty_request(next_tensordict)
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        envs = self._gym_envs()
        flags = None if tensordict is None else tensordict.get(self.restore_key, None)
        if flags is not None and flags.any():
            states = tensordict.get(self.request_key).reshape(len(envs), -1)
            base = base_env_of(self.parent)
            for i in flags.reshape(-1).nonzero().reshape(-1).tolist():
                obs = restore(envs[i], decode_state(states[i]), new_episode=True)
                if not base.batch_size:
                    tensordict_reset.update(base.read_obs(obs))
                else:
                    stacked = base.read_obs(_stack_like([obs] * len(envs)))
                    for key, value in stacked.items():
                        tensordict_reset.get(key)[i] = value[i]
        self._write_states(tensordict_reset)
        self._empty_request(tensordict_reset)
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "EnvSnapshot reads the state of the live gymnasium envs under it: it works inside an env only "
            "(first on a TorchRL env over gymnasium), not on collected batches or replay-buffer samples"
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._gym_envs()  # validate, and size the buffers, when the specs are built
        observation_spec[self.state_key] = Unbounded(shape=(*observation_spec.shape, self.capacity), dtype=torch.uint8)
        observation_spec.update(self._request_spec(observation_spec.shape))
        return observation_spec

    def transform_state_spec(self, state_spec: Composite) -> Composite:
        self._gym_envs()
        state_spec.update(self._request_spec(state_spec.shape))
        return state_spec

    def _request_spec(self, shape: torch.Size) -> Composite:
        return Composite(
            {
                self.request_key: Unbounded(shape=(*shape, self.capacity), dtype=torch.uint8),
                self.restore_key: Binary(n=1, shape=(*shape, 1), dtype=torch.bool),
            },
            shape=shape,
        )


def _transforms(t) -> list:
    return list(t.transforms) if isinstance(t, Compose) else [t]


def _stack_like(obs: list):
    """Stack single-env gymnasium observations (arrays or dicts of arrays) into a batch."""
    import numpy as np

    if isinstance(obs[0], dict):
        return {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    return np.stack(obs)


class AdaptiveResetShare:
    """The share of resets that start from the memory, adapted epoch by epoch.

    Appendix A restores a memory state at every reset; on a task whose start
    the policy must learn from (MiniGrid's fixed layout) the policy then never
    trains from it, and on one whose start is familiar at once (Montezuma's
    first room) every fresh start is wasted. Four rules set the share ``p``,
    each clipped to ``[low, high]`` (both kinds of episode stay, so the
    signal stays measured):

    * ``rule="new_states"`` reacts to how often episodes from the env's own
      start still reach new states: an episode *reaches new states* if some
      state of it is more novel than the least novel state of the previous
      epoch's memory (the top ``K`` of that epoch). Over the episodes from the
      env's start that ended in an epoch, with ``q`` the share that reached
      new states::

          p <- clip((1 - w) p + w (1 - q), low, high)

      so fresh starts that keep finding new states pull the share down, and
      fresh starts that find nothing push it up. An epoch without such an
      episode keeps ``p``. A long episode nearly always holds one state above
      a top-``K`` bar, so on Montezuma ``q`` stays near 1 and ``p`` at ``low``.
    * ``rule="success_gap"`` reacts to what the policy can do from each kind
      of start: ``s_m`` and ``s_s``, the success rates of the episodes from the
      memory and from the env's start (an episode succeeds if it reached the
      goal, ``is_success``, or, on a task without one, earned a positive
      extrinsic reward), each a running rate over epochs (``w``-weighted
      sums of successes and of episodes)::

          p <- high                                    while s_m <= s_s
          p <- low + (high - low) * s_s / s_m          once the start lags

      Nothing found yet, or found from the start as often as from the memory:
      explore from the memory (Appendix A); the memory's episodes succeed where
      the start's do not: train from the start, until it catches up. Both
      rates can be tiny (the memory's fades once its states move away from
      the goal), and then one lucky success from the start turns the share
      back up: on MultiRoom it went back to 0.9 with the start still failing.
    * ``rule="start_success"`` reads the start's own success rate ``s_s``
      (as above) and whether anything succeeded yet::

          p <- high                                    until some episode succeeds
          p <- low + (high - low) * s_s                from then on

      Explore from the memory until the goal is found (from either kind of
      start); then train from the env's start, handing episodes back to the
      memory as the start's success rate climbs.
    * ``rule="goal_learned"`` explores, then trains from the start, the two
      phases of Go-Explore (Ecoffet et al. 2021), with the switch between
      them set by what the policy has learned rather than by one lucky
      episode::

          p <- explore                                 until s_m >= switch_at
          p <- low + (high - low) * s_s                from then on (latched)

      where ``s_m`` counts only episodes that reached the task's goal flag
      (``is_success``): on a task without one (Atari) there is no goal to
      learn, the switch never comes and the share stays at ``explore``
      (default 1, Appendix A's premise, run for run). On MiniGrid the
      premise's episodes learn the goal from the memory's states within
      23k-252k frames, where one early lucky success made ``start_success``
      drop to its floor before anything was learned.

    Keyword Args:
        rule: ``"new_states"``, ``"success_gap"``, ``"start_success"`` or ``"goal_learned"``.
            Default: ``"goal_learned"``, the rule the grids keep (the others
            are kept for their grid cells and for comparison).
        initial: the share before any epoch. Default: 0.5 (``goal_learned``: ``explore``).
        low: the share's lower bound. Default: 0.1.
        high: the share's upper bound. Default: 0.9.
        smoothing: ``w``, the weight of the newest epoch. Default: 0.2.
        explore: ``goal_learned``'s share before the switch. Default: 1.0.
        switch_at: ``goal_learned``'s switch: the running goal rate of the
            memory's episodes. Default: 0.5.

    Examples:
        >>> share = AdaptiveResetShare(rule="new_states")
        >>> for reached in (False, False, False, True):
        ...     share.episode_ended(from_memory=False, reached_new=reached)
        >>> share.epoch_ended(); round(share.probability, 3)  # q = 0.25: 0.8 * 0.5 + 0.2 * 0.75
        0.55
        >>> gap = AdaptiveResetShare(rule="success_gap")
        >>> gap.episode_ended(from_memory=True, reached_new=False, succeeded=True)
        >>> gap.episode_ended(from_memory=False, reached_new=False, succeeded=False)
        >>> gap.epoch_ended(); round(gap.probability, 3)  # s_m = 1 > s_s = 0: train from the start
        0.1
        >>> learned = AdaptiveResetShare(rule="goal_learned")
        >>> learned.episode_ended(from_memory=True, reached_new=False, succeeded=True, goal=True)
        >>> learned.epoch_ended(); learned.probability, learned.switched  # s_m = 1 >= 0.5, s_s none yet: 0.1
        (0.1, True)
    """

    RULES = ("new_states", "success_gap", "start_success", "goal_learned")

    def __init__(
        self,
        *,
        rule: str = "goal_learned",
        initial: float | None = None,
        low: float = 0.1,
        high: float = 0.9,
        smoothing: float = 0.2,
        explore: float = 1.0,
        switch_at: float = 0.5,
    ):
        if rule not in self.RULES:
            raise ValueError(f"rule must be one of {', '.join(self.RULES)}, got {rule!r}")
        if not 0.0 <= explore <= 1.0:
            raise ValueError(f"explore must lie in [0, 1], got {explore}")
        if not 0.0 < switch_at <= 1.0:
            raise ValueError(f"switch_at must lie in (0, 1], got {switch_at}")
        if initial is None:
            initial = explore if rule == "goal_learned" else 0.5
        if rule != "goal_learned" and not 0.0 <= low <= initial <= high <= 1.0:
            raise ValueError(f"need 0 <= low <= initial <= high <= 1, got low={low}, initial={initial}, high={high}")
        if rule == "goal_learned" and not 0.0 <= low <= high <= 1.0:
            raise ValueError(f"need 0 <= low <= high <= 1, got low={low}, high={high}")
        if not 0.0 < smoothing <= 1.0:
            raise ValueError(f"smoothing must lie in (0, 1], got {smoothing}")
        self.rule = rule
        self.explore, self.switch_at = float(explore), float(switch_at)
        self.probability, self.low, self.high, self.smoothing = (
            float(initial),
            float(low),
            float(high),
            float(smoothing),
        )
        self._reached = 0  # new_states: this epoch's fresh-start episodes that reached new states
        # this epoch's [episodes, successes] from the memory and from the start, and (success rules) their running sums
        self._epoch = {"memory": [0, 0], "start": [0, 0]}
        self._running = {"memory": [0.0, 0.0], "start": [0.0, 0.0]}
        self.found = False  # start_success: some episode has succeeded
        self.switched = False  # goal_learned: the memory's episodes have learned the goal

    def episode_ended(
        self, *, from_memory: bool, reached_new: bool, succeeded: bool = False, goal: bool = False
    ) -> None:
        """Count one ended episode: where it started, whether it reached a state
        above the memory's bar, whether it succeeded, and whether that success
        was the task's goal flag (``goal``; False where the env has none and a
        positive reward stood in for it)."""
        if not from_memory:
            self._reached += bool(reached_new)
        counts = self._epoch["memory" if from_memory else "start"]
        counts[0] += 1
        # goal_learned counts the goal flag only: a positive reward (Montezuma's key) is not the task's goal
        counts[1] += bool(succeeded and (goal or self.rule != "goal_learned"))
        self.found = self.found or bool(succeeded)

    def success_rates(self) -> tuple[float | None, float | None]:
        """``(s_m, s_s)``: the running success rates from the memory and from the start (None: no episode yet)."""
        return tuple(w / n if n > 0 else None for n, w in (self._running["memory"], self._running["start"]))

    def epoch_ended(self) -> None:
        if self.rule == "new_states":
            ended = self._epoch["start"][0]
            if ended:
                q = self._reached / ended
                p = (1 - self.smoothing) * self.probability + self.smoothing * (1 - q)
                self.probability = min(self.high, max(self.low, p))
        else:
            w = self.smoothing
            for kind, (n, wins) in self._epoch.items():
                run = self._running[kind]
                if n or run[0]:
                    run[0], run[1] = (1 - w) * run[0] + w * n, (1 - w) * run[1] + w * wins
            s_m, s_s = self.success_rates()
            if self.rule == "goal_learned":
                self.switched = self.switched or (s_m is not None and s_m >= self.switch_at)
                self.probability = self.low + (self.high - self.low) * (s_s or 0.0) if self.switched else self.explore
            elif self.rule == "start_success":
                if self.found:
                    self.probability = self.low + (self.high - self.low) * (s_s or 0.0)
                elif s_m is not None or s_s is not None:
                    self.probability = self.high
            elif s_m is not None or s_s is not None:
                s_m, s_s = s_m or 0.0, s_s or 0.0
                gap = s_m > s_s
                self.probability = self.low + (self.high - self.low) * s_s / s_m if gap else self.high
        self._reached = 0
        self._epoch = {"memory": [0, 0], "start": [0, 0]}

    def state_dict(self) -> dict:
        return {
            "rule": self.rule,
            "probability": self.probability,
            "reached": self._reached,
            "epoch": {k: list(v) for k, v in self._epoch.items()},
            "running": {k: list(v) for k, v in self._running.items()},
            "found": self.found,
            "switched": self.switched,
        }

    def load_state_dict(self, state: dict) -> None:
        rule = state.get("rule", "new_states")  # checkpoints from before success_gap hold new_states' state
        if rule != self.rule:
            raise ValueError(f"this share's rule is {self.rule}, the checkpoint's {rule}: set memory_share_rule={rule}")
        self.probability, self._reached = float(state["probability"]), int(state["reached"])
        if "epoch" in state:
            self._epoch = {k: [int(a) for a in v] for k, v in state["epoch"].items()}
            self._running = {k: [float(a) for a in v] for k, v in state["running"].items()}
        else:  # before success_gap: only the epoch's fresh-start episodes were counted
            self._epoch = {"memory": [0, 0], "start": [int(state["ended"]), 0]}
        self.found = bool(state.get("found", False))
        self.switched = bool(state.get("switched", False))


class ResetToNovelState(Transform):
    """Start episodes from novel states of the previous epoch (the resettable premise).

    Goes after a :class:`~torchrl_adventurer.envs.NoveltyTransform`, on any
    TorchRL env whose gymnasium-backed envs carry an :class:`EnvSnapshot`:
    a single env, a ``SerialEnv`` or a ``ParallelEnv`` of them, or
    :func:`~torchrl_adventurer.envs.factory.make_env` with ``snapshots=True``.
    All envs share the memory, and the novelty of all of them is scored in one
    batch. It reads the states from the tensordict, so it never reaches into
    the envs, and a restore is a reset of the env under it: the transforms
    between :class:`EnvSnapshot` and this one see the restored observation.

    * ``_step``: offers each env's new state (``env_state``) with its novelty
      to the memory; counts the steps of the memory's epoch. It removes
      ``env_state`` from what it passes on, so a collector does not store it.
    * ``_reset``: for each env being reset, once the previous epoch's memory is
      non-empty, asks (with probability ``probability``) for a sampled state
      instead of the env's initial state, and writes that state's stored
      novelty (with the memory's ``ranking="uniform"``, it keeps the
      estimator's score of the restored state); in the first epoch it is a
      plain reset. A restored state starts
      a new episode with the full step cap.

    * **Delayed admission.** A candidate state (one novel enough to enter)
      only enters the memory ``admit_delay`` steps later, and only if the
      episode neither terminated nor lost a life in between (read from
      ``lives_key`` when the env reports it; Atari does). Death animations and
      falls are novel to every estimator, and a memory of states a few steps
      from losing a life restores episodes that end at once. States of a
      truncated episode are admitted at the truncation. ``admit_delay=0``
      admits at once.
    * **Which episodes feed the memory** (``admit_from``). ``"all"``
      (Appendix A): every episode's states are candidates. ``"memory"``: only
      those of episodes that started from the memory, and any episode's while
      the previous epoch's memory is empty (the first epoch, or after an epoch
      that admitted nothing). Meant for a share below 1: once most episodes
      start from the memory, the states near the env's start grow rare and may
      score as novel, so the episodes from the start could pull the memory
      back there.

    Writes ``reset_from_memory`` (bool, whether the running episode started
    from memory), ``memory_novelty`` (min / mean / max novelty of the previous
    epoch's memory) and ``memory_near_death`` (:meth:`near_death_share` so
    far). :attr:`dropped_near_death` and :attr:`admitted` count the candidates
    left out and let in.

    Args:
        memory: the :class:`NoveltyMemory`.

    Keyword Args:
        novelty_key: where the novelty of the new state is. Default: ``"novelty"``.
        probability: chance that a reset uses the memory, or an
            :class:`AdaptiveResetShare` that sets it epoch by epoch. Default: 1.0.
        admit_delay: steps a candidate waits before it enters. Default: 12
            (Montezuma's death sequence is about 12 agent steps long).
        admit_from: ``"all"`` or ``"memory"``: which episodes' states may
            enter the memory (above). Default: ``"all"``.
        lives_key: the observation key of the lives count. Default: ``"lives"``
            (ignored when the env has no such key).
        success_key: where the env reports reaching the goal; the
            ``success_gap`` share counts an episode with it (or, on an env
            without it, with a positive ``reward_key``) as a success.
            Default: ``"is_success"``.
        reward_key: the extrinsic reward. Default: ``"reward"``.
        state_key: :class:`EnvSnapshot`'s key of the env's encoded state. Default: ``"env_state"``.
        request_key: :class:`EnvSnapshot`'s key of a state to restore at reset. Default: ``"restore_state"``.
        restore_key: :class:`EnvSnapshot`'s key of whether to restore it. Default: ``"restore"``.
    """

    ADMIT_FROM = ("all", "memory")

    def __init__(
        self,
        memory: NoveltyMemory,
        *,
        novelty_key: NestedKey = K.NOVELTY,
        probability: float | AdaptiveResetShare = 1.0,
        admit_delay: int = 12,
        admit_from: Literal["all", "memory"] = "all",
        lives_key: NestedKey = K.LIVES,
        success_key: NestedKey = K.IS_SUCCESS,
        reward_key: NestedKey = "reward",
        state_key: NestedKey = K.ENV_STATE,
        request_key: NestedKey = K.RESTORE_STATE,
        restore_key: NestedKey = K.RESTORE,
    ):
        super().__init__(
            in_keys=[novelty_key, state_key], out_keys=[K.RESET_FROM_MEMORY, K.MEMORY_NOVELTY, K.MEMORY_NEAR_DEATH]
        )
        if not isinstance(memory, NoveltyMemory):
            raise TypeError(f"ResetToNovelState needs a NoveltyMemory, got {type(memory).__name__}")
        self.share = probability if isinstance(probability, AdaptiveResetShare) else None
        if self.share is None and not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability must lie in [0, 1] or be an AdaptiveResetShare, got {probability}")
        if admit_delay < 0:
            raise ValueError(f"admit_delay must be >= 0, got {admit_delay}")
        if admit_from not in self.ADMIT_FROM:
            raise ValueError(f"admit_from must be one of {', '.join(self.ADMIT_FROM)}, got {admit_from!r}")
        self.admit_from = admit_from
        self.memory = memory
        self._probability = None if self.share is not None else float(probability)
        self.admit_delay = int(admit_delay)
        self.novelty_key, self.lives_key = novelty_key, lives_key
        self.success_key, self.reward_key = success_key, reward_key
        self.state_key, self.request_key, self.restore_key = state_key, request_key, restore_key
        self._rng = random.Random(None if memory.seed is None else memory.seed + 1)
        self._from_memory: torch.Tensor | None = None
        self._requested: dict[int, float] = {}
        self._batch_shape = torch.Size([])
        self._pending: list[deque] = []
        self._lives: list[int | None] = []
        self._reached: list[bool] = []  # per env: the running episode reached a state above the memory's bar
        self._succeeded: list[bool] = []  # per env: the running episode reached the goal (or a positive reward)
        self.dropped_near_death = 0
        self.admitted = 0

    @property
    def probability(self) -> float:
        """The chance that a reset uses the memory now."""
        return self.share.probability if self.share is not None else self._probability

    def _num_envs(self, shape: torch.Size) -> int:
        n = shape.numel()
        if len(self._pending) != n:
            self._pending, self._lives = [deque() for _ in range(n)], [None] * n
            self._reached, self._succeeded = [False] * n, [False] * n
        return n

    def _flag_buffer(self, shape: torch.Size) -> torch.Tensor:
        if self._from_memory is None or self._from_memory.shape != (*shape, 1):
            self._from_memory = torch.zeros(*shape, 1, dtype=torch.bool)
        return self._from_memory

    def _flags(self, td: TensorDictBase) -> TensorDictBase:
        shape = td.batch_size
        td = td.exclude(self.state_key, self.request_key, self.restore_key)
        td.set(K.RESET_FROM_MEMORY, self._flag_buffer(shape).clone())
        td.set(K.MEMORY_NOVELTY, torch.tensor(self.memory.stats(), dtype=torch.float32).expand(*shape, 3).clone())
        td.set(K.MEMORY_NEAR_DEATH, torch.full((*shape, 1), self.near_death_share(), dtype=torch.float32))
        return td

    def _admit(self, pending: deque, *, due_only: bool) -> None:
        """Move the candidates whose wait is over (all of them unless ``due_only``) into the memory."""
        while pending and (not due_only or pending[0][0] <= 0):
            _, b, state = pending.popleft()
            if self.memory.add(b, state):
                self.admitted += 1

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        n = self._num_envs(next_tensordict.batch_size)
        novelty = next_tensordict.get(self.novelty_key).reshape(-1).tolist()
        states = next_tensordict.get(self.state_key).reshape(n, -1)
        lives = next_tensordict.get(self.lives_key, None)
        lives = [None] * n if lives is None else lives.reshape(n, -1)[:, 0].tolist()
        terminated = next_tensordict.get("terminated").reshape(-1).tolist()
        done = next_tensordict.get("done").reshape(-1).tolist()
        # each env's episode from memory? (read by the adaptive share and by admit_from=memory)
        flags = (
            self._flag_buffer(next_tensordict.batch_size).view(-1).tolist()
            if self.share is not None or self.admit_from == "memory"
            else None
        )
        if self.share is not None:
            bar = self.memory.stats()[0] if self.memory.previous_size else math.inf
            success = next_tensordict.get(self.success_key, None)
            goal = success is not None
            if not goal:  # a task without a goal flag (Atari): any positive extrinsic reward
                success = next_tensordict.get(self.reward_key) > 0
            success = success.reshape(n, -1).any(-1).tolist()
            for i, b in enumerate(novelty):
                self._reached[i] = self._reached[i] or b > bar
                self._succeeded[i] = self._succeeded[i] or success[i]
                if done[i]:
                    self.share.episode_ended(
                        from_memory=flags[i], reached_new=self._reached[i], succeeded=self._succeeded[i], goal=goal
                    )
                    self._reached[i] = self._succeeded[i] = False
        epochs = self.memory.epochs
        # admit_from=memory: the episodes from the env's start offer no state while the memory holds some
        offers = flags if self.admit_from == "memory" and self.memory.previous_size else [True] * n
        for i, b in enumerate(novelty):
            pending = self._pending[i]
            died = bool(terminated[i]) or (
                lives[i] is not None and self._lives[i] is not None and lives[i] < self._lives[i]
            )
            self._lives[i] = lives[i]
            # every pending entry ages by one step: (steps left, novelty, encoded state)
            for j, (left, pb, st) in enumerate(pending):
                pending[j] = (left - 1, pb, st)
            if died:
                self.dropped_near_death += len(pending)
                pending.clear()
                continue
            # ranked by its novelty, or by a draw (memory_ranking=uniform) taken only for a state that may enter
            if offers[i] and not done[i] and self.memory.would_enter(rank := self.memory.priority(b)):
                pending.append((self.admit_delay, rank, states[i].clone()))
            self._admit(pending, due_only=not done[i])  # a truncated episode ended without a death
        self.memory.tick(n)
        if self.share is not None and self.memory.epochs != epochs:
            self.share.epoch_ended()
        return self._flags(next_tensordict)

    def near_death_share(self) -> float:
        """Share of the candidates left out because a life was lost (or the
        game ended) within ``admit_delay`` steps: without the delay, these
        would have entered the memory."""
        total = self.dropped_near_death + self.admitted
        return self.dropped_near_death / total if total else 0.0

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        """Before the env under it resets: choose the envs that start from memory
        and write their states as :class:`EnvSnapshot`'s restore requests."""
        shape = self._batch_shape
        n = self._num_envs(shape)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = [True] * n if mask is None else mask.reshape(n, -1).any(-1).tolist()
        self._requested = {}
        if not self.memory.previous_size:
            return tensordict
        chosen = [(i, *self.memory.sample()) for i in range(n) if mask[i] and self._rng.random() < self.probability]
        if not chosen:
            return tensordict
        width = max(int(s.numel()) for _, s, _ in chosen)
        states = torch.zeros(n, width, dtype=torch.uint8)
        flags = torch.zeros(n, 1, dtype=torch.bool)
        for i, state, b in chosen:
            states[i, : state.numel()] = state
            flags[i] = True
            self._requested[i] = b
        if tensordict is None:
            tensordict = TensorDict(batch_size=shape)
            if shape:
                tensordict.set("_reset", torch.ones(*shape, 1, dtype=torch.bool))
        else:
            tensordict = tensordict.clone(False)
        tensordict.set(self.request_key, states.reshape(*shape, width))
        tensordict.set(self.restore_key, flags.reshape(*shape, 1))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = tensordict_reset.batch_size  # () for a single env, (N,) for a batch
        n = self._num_envs(shape)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = [True] * n if mask is None else mask.reshape(n, -1).any(-1).tolist()
        flags = self._flag_buffer(shape).view(-1)
        novelty = tensordict_reset.get(self.novelty_key).view(n, -1)
        for i in range(n):
            if mask[i]:
                flags[i] = i in self._requested
                if i in self._requested and self.memory.ranking == "novelty":  # (uniform: it kept a draw)
                    novelty[i] = self._requested[i]
        self._requested = {}
        lives = tensordict_reset.get(self.lives_key, None)
        lives = [None] * n if lives is None else lives.reshape(n, -1)[:, 0].tolist()
        for i in range(n):
            if mask[i]:
                self._lives[i] = lives[i]  # the new episode's count (a restored state's own)
        return self._flags(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec.shape
        self._batch_shape = shape  # the env's batch shape, for the resets that come with no tensordict
        if self.state_key not in observation_spec.keys():
            raise SnapshotError(_NO_SNAPSHOT.format(key=self.state_key))
        for key in (self.state_key, self.request_key, self.restore_key):  # read here, not passed on
            if key in observation_spec.keys(True):
                del observation_spec[key]
        observation_spec[K.RESET_FROM_MEMORY] = Binary(n=1, shape=(*shape, 1), dtype=torch.bool)
        observation_spec[K.MEMORY_NOVELTY] = Unbounded(shape=(*shape, 3), dtype=torch.float32)
        observation_spec[K.MEMORY_NEAR_DEATH] = Unbounded(shape=(*shape, 1), dtype=torch.float32)
        return observation_spec

    def transform_state_spec(self, state_spec: Composite) -> Composite:
        if self.request_key not in state_spec.keys() or self.restore_key not in state_spec.keys():
            raise SnapshotError(_NO_SNAPSHOT.format(key=self.request_key))
        del state_spec[self.request_key]
        del state_spec[self.restore_key]
        return state_spec


_NO_SNAPSHOT = (
    "ResetToNovelState reads and restores the envs' states through {key!r}, which no EnvSnapshot provides: put "
    "EnvSnapshot() first on each gymnasium-backed env (TransformedEnv(GymEnv(...), EnvSnapshot()), inside each "
    "SerialEnv / ParallelEnv sub-env), or build the env with make_env(..., snapshots=True)"
)
