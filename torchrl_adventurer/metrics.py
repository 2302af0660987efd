"""Exploration metrics of collected batches, and the estimator's familiarisation diagnostic."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from . import keys as K
from .envs.atari import MONTEZUMA_KEY_BITS
from .envs.factory import task_spec

__all__ = [
    "CELL_BIN",
    "DIAGNOSTICS",
    "OBJECT_BIN",
    "OBJECT_MOVED",
    "OBJECT_TURNED",
    "TURN_BIN",
    "ExplorationMetrics",
    "Familiarity",
    "ProgressPostfix",
    "advantage_logs",
    "exploration_metrics",
    "intrinsic_logs",
]

#: side of the square bins of Montezuma's (x, y) RAM position for ``train/binned_cells``
CELL_BIN = 8
#: side (metres) of the cubic bins of FetchPickAndPlace's object position
OBJECT_BIN = 0.02
#: displacement (metres) from its start above which an object counts as moved
OBJECT_MOVED = 0.02
#: angle (radians) from its start orientation above which the Hand's block counts as turned: a quarter
#: turn, past the wobble of a hand that moves at random (the HandManipulateBlock grid's random arm gives its rate)
OBJECT_TURNED = torch.pi / 2
#: side (radians) of the bins of the Euler angles of the Hand's block's turn: 30 degrees, 12 x 6 x 12 cells
TURN_BIN = torch.pi / 6


def exploration_metrics(env: str) -> tuple[str, ...]:
    """The metrics that say how far a run explored on a task (its
    :attr:`~torchrl_adventurer.envs.factory.TaskSpec.metrics`; the exploration
    benchmark aggregates them, the recipe draws them)."""
    return task_spec(env).metrics


#: what the intrinsic stream did, drawn beside the exploration metrics
DIAGNOSTICS = (
    "train/entropy",
    "novelty/mean",
    "novelty/episodic_mean",
    "novelty/intrinsic_reward_mean",
    "novelty/intrinsic_reward_std",
    "novelty/familiarity",
    "novelty/familiarity_drop",
)


class ProgressPostfix:
    """What the progress bar shows beside SPS: the return, and how far the run
    explored (Atari: rooms and 8-pixel cells; MiniGrid: success, rooms and
    cells; robotics: success). A metric logged only in some batches (an
    episode's return, success) keeps its last value, so the bar never blanks.

    >>> bar = ProgressPostfix()
    >>> bar({"train/episode_return": 0.0, "train/rooms_visited": 1.0, "train/binned_cells": 42.0, "time/sps": 512.7})
    {'ret': '0', 'rooms': '1', 'cells': '42', 'sps': '512'}
    >>> bar({"train/rooms_visited": 2.0, "train/binned_cells": 60.0, "time/sps": 498.1})
    {'ret': '0', 'rooms': '2', 'cells': '60', 'sps': '498'}
    """

    #: (log key, label, format), in the order shown; Montezuma's binned cells come after its 1-pixel ones,
    #: and overwrite them
    SHOWN = (
        ("train/episode_return", "ret", "{:.3g}"),
        ("train/success_rate", "success", "{:.2f}"),
        ("train/rooms_visited", "rooms", "{:.0f}"),
        ("train/cells_visited", "cells", "{:.0f}"),
        ("train/binned_cells", "cells", "{:.0f}"),
        ("time/sps", "sps", "{:.0f}"),
    )

    def __init__(self):
        self.last: dict[str, str] = {}

    def __call__(self, logs: dict[str, float]) -> dict[str, str]:
        for key, label, fmt in self.SHOWN:
            if key in logs:
                self.last[label] = fmt.format(int(logs[key]) if label == "sps" else logs[key])
        return dict(self.last)


def intrinsic_logs(batch: TensorDictBase) -> dict[str, float]:
    """The novelty and intrinsic reward of a batch (``novelty/*``)."""
    b, r_i = batch.get(("next", K.NOVELTY)), batch.get(("next", K.INTRINSIC_REWARD))
    logs = {
        "novelty/mean": float(b.mean()),
        "novelty/intrinsic_reward_mean": float(r_i.mean()),
        "novelty/intrinsic_reward_std": float(r_i.std()),
        "novelty/intrinsic_reward_negative": float((r_i < 0).float().mean()),
    }
    episodic = batch.get(("next", K.EPISODIC_NOVELTY), None)
    if episodic is not None:
        logs["novelty/episodic_mean"] = float(episodic.mean())
    return logs


def _explained_variance(pred: torch.Tensor, target: torch.Tensor) -> float:
    return float(1 - (target - pred).var() / target.var().clamp_min(1e-8))


def advantage_logs(batch: TensorDictBase, beta: float) -> dict[str, float]:
    """How well each critic fits its stream, and the two streams as they enter
    PPO's advantage normalisation: A_e and beta * A_i (``train/*``)."""
    return {
        "train/explained_variance_ext": _explained_variance(
            batch.get(K.STATE_VALUE_EXT), batch.get(K.VALUE_TARGET_EXT)
        ),
        "train/explained_variance_int": _explained_variance(
            batch.get(K.STATE_VALUE_INT), batch.get(K.VALUE_TARGET_INT)
        ),
        "train/advantage_ext_std": float(batch.get(K.ADVANTAGE_EXT).std()),
        "train/advantage_int_std": float(beta * batch.get(K.ADVANTAGE_INT).std()),
    }


class Familiarity:
    """The per-batch familiarisation diagnostic: does the estimator learn the
    states it is trained on faster than it learns states like them?

    After an update, :meth:`trained` keeps the novelty of (up to ``n``) states
    the estimator has just trained on, scored with the updated weights. At the
    next batch, :meth:`heldout` takes the same number of that batch's states,
    scored by the same weights before anything trains on them, and returns
    ``novelty/familiarity``: the held-out mean minus the trained mean, in units
    of the held-out std. Positive: trained states are more familiar than fresh
    ones (the estimator has learnt them); about 0: it has not. With the drop of
    the trained states themselves (``NoveltyTrainer.update``'s
    ``familiarity_drop``) it shows how fast a visited region becomes familiar.
    """

    def __init__(self, n: int = 256):
        self.n = n
        self._trained: torch.Tensor | None = None

    def trained(self, scores: torch.Tensor) -> None:
        self._trained = scores.reshape(-1)[: self.n].detach().float()

    def heldout(self, scores: torch.Tensor) -> dict[str, float]:
        if self._trained is None:
            return {}
        fresh = scores.reshape(-1)
        fresh = fresh[torch.randperm(fresh.numel())[: self._trained.numel()]].float()
        gap = (fresh.mean() - self._trained.mean()) / fresh.std().clamp_min(1e-8)
        return {"novelty/familiarity": float(gap)}


def _popcount(x: torch.Tensor) -> torch.Tensor:
    return sum((x >> b) & 1 for b in range(8))


def _count(counts: dict[tuple[int, ...], int], cells: torch.Tensor) -> None:
    """Add one step per row of ``cells`` ``[N, d]`` to ``counts``."""
    where, n = cells.unique(dim=0, return_counts=True)
    for c, k in zip(map(tuple, where.tolist()), n.tolist()):
        counts[c] = counts.get(c, 0) + k


def _counted(counts: dict[tuple[int, ...], int]) -> list[list[int]]:
    return [[*c, n] for c, n in sorted(counts.items())]


def _uncounted(rows) -> dict[tuple[int, ...], int]:
    """Back from :func:`_counted`; rows of checkpoints from before the counts
    hold the cell only (room, x, y or x, y, z), and read as 0 steps."""
    return {tuple(r[:3]): int(r[3]) if len(r) > 3 else 0 for r in rows}


class ExplorationMetrics:
    """Exploration metrics of the collected batches, cumulative over the run.

    Every task: ``train/episode_return`` (game score), ``train/episodes`` and,
    for robotics, ``train/success_rate`` of the episodes that ended in the batch.

    Montezuma (from the ``ram_cell`` RAM bytes room, x, y, inventory):

    * ``train/binned_cells``: distinct ``(room, x // 8, y // 8)`` cells. At
      1-pixel resolution (``train/cells_visited``, kept for old runs) jumps,
      falls and death animations each add dozens of cells: 21 % of a random
      policy's cells fall in the 12 steps before a life is lost. 8-pixel bins
      (``CELL_BIN``) count places, not poses; Go-Explore bins the same way.
    * ``train/rooms_visited``, ``train/key_pickups`` (steps at which a key
      entered the inventory) and ``train/doors_opened`` (steps at which a key
      left it: a door uses one up), cumulative.

    MiniGrid (from ``agent_cell``, x, y, room): ``train/cells_visited``, the
    distinct grid cells the agent has stood on, and ``train/rooms_visited``
    (MultiRoom's rooms; other layouts count as one).

    Robotics (from the env's ``object_position`` / ``object_displacement``):
    ``train/object_moved_rate``, the share of the batch's ended episodes in
    which the object got more than 2 cm (``OBJECT_MOVED``) from its start, and
    ``train/object_cells``, distinct 2 cm cubes (``OBJECT_BIN``) the object
    has been in; on Fetch, ``train/gripper_cells``, the same for the gripper.
    ``object_cells`` / ``gripper_cells`` count the steps spent in each cube
    (the coverage picture, :func:`~torchrl_adventurer.maps.plot_fetch_coverage`).
    On the Hand tasks, whose goal is an orientation (from ``object_rotation``
    / ``object_turn``): ``train/object_turned_rate``, the share of the batch's
    ended episodes in which the block turned more than a quarter turn
    (``OBJECT_TURNED``) from its start, and ``train/turn_cells``, the distinct
    30-degree cells (``TURN_BIN``) of the Euler angles of its turn from its
    start. The start and the goal orientations are uniformly random, so it is
    the turn, not the orientation, that tells how much of what the task asks
    the policy has produced.
    """

    def __init__(self):
        self.rooms: set[int] = set()
        self.cells: set[tuple[int, int, int]] = set()
        self.visits: dict[tuple[int, int], int] = {}  # MiniGrid: steps spent on each (x, y)
        self.binned: dict[tuple[int, int, int], int] = {}  # Montezuma: steps spent in each (room, x // 8, y // 8)
        self.object_cells: dict[tuple[int, int, int], int] = {}  # robotics: steps the object spent in each 2 cm cube
        self.gripper_cells: dict[tuple[int, int, int], int] = {}  # Fetch: steps the gripper spent in each
        self.turn_cells: dict[tuple[int, int, int], int] = {}  # Hand: steps the block's turn spent in each
        self.key_pickups = 0
        self.doors_opened = 0

    def state_dict(self) -> dict:
        return {
            "rooms": sorted(self.rooms),
            "cells": [list(c) for c in sorted(self.cells)],
            "binned": _counted(self.binned),
            "object_cells": _counted(self.object_cells),
            "gripper_cells": _counted(self.gripper_cells),
            "turn_cells": _counted(self.turn_cells),
            "key_pickups": self.key_pickups,
            "doors_opened": self.doors_opened,
            "visits": [[x, y, n] for (x, y), n in sorted(self.visits.items())],
        }

    def load_state_dict(self, state: dict) -> None:
        self.rooms = set(state["rooms"])
        self.cells = {tuple(c) for c in state["cells"]}
        self.binned = _uncounted(state.get("binned", ()))
        self.object_cells = _uncounted(state.get("object_cells", ()))
        self.gripper_cells = _uncounted(state.get("gripper_cells", ()))
        self.turn_cells = _uncounted(state.get("turn_cells", ()))
        self.key_pickups = int(state.get("key_pickups", 0))
        self.doors_opened = int(state.get("doors_opened", 0))
        self.visits = {(x, y): n for x, y, n in state.get("visits", ())}

    def __call__(self, batch: TensorDictBase) -> dict[str, float]:
        nxt = batch.get("next")
        done = nxt.get("done").squeeze(-1)
        out: dict[str, float] = {}
        if done.any():
            out["train/episode_return"] = float(nxt.get(K.EPISODE_REWARD).squeeze(-1)[done].mean())
            out["train/episodes"] = float(done.sum())
            if K.IS_SUCCESS in nxt.keys():
                out["train/success_rate"] = float(nxt.get(K.IS_SUCCESS).reshape(done.shape)[done].float().mean())
            if K.OBJECT_DISPLACEMENT in nxt.keys():
                moved = nxt.get(K.OBJECT_DISPLACEMENT).reshape(done.shape)[done] > OBJECT_MOVED
                out["train/object_moved_rate"] = float(moved.float().mean())
            if K.OBJECT_ROTATION in nxt.keys():
                turned = nxt.get(K.OBJECT_ROTATION).reshape(done.shape)[done] > OBJECT_TURNED
                out["train/object_turned_rate"] = float(turned.float().mean())
        if K.OBJECT_POSITION in nxt.keys():
            _count(
                self.object_cells,
                torch.div(nxt.get(K.OBJECT_POSITION).reshape(-1, 3), OBJECT_BIN, rounding_mode="floor").long(),
            )
            out["train/object_cells"] = float(len(self.object_cells))
        if K.GRIPPER_POSITION in nxt.keys():
            _count(
                self.gripper_cells,
                torch.div(nxt.get(K.GRIPPER_POSITION).reshape(-1, 3), OBJECT_BIN, rounding_mode="floor").long(),
            )
            out["train/gripper_cells"] = float(len(self.gripper_cells))
        if K.OBJECT_TURN in nxt.keys():
            turns = torch.div(nxt.get(K.OBJECT_TURN).reshape(-1, 3), TURN_BIN, rounding_mode="floor").long()
            _count(self.turn_cells, turns)
            out["train/turn_cells"] = float(len(self.turn_cells))
        if K.RESET_FROM_MEMORY in nxt.keys():
            flags = nxt.get(K.RESET_FROM_MEMORY).reshape(done.shape)
            # the share of the batch's steps taken in episodes that started from the memory: the premise's
            # share of the training data, which differs from its share of episodes when their lengths differ
            out["train/frames_from_memory"] = float(flags.float().mean())
            if done.any():
                out["train/episodes_from_memory"] = float(flags[done].float().mean())
            mem = nxt.get(K.MEMORY_NOVELTY)[..., -1, :].reshape(-1, 3)  # last step of each env
            out["novelty/memory_min"], out["novelty/memory_mean"], out["novelty/memory_max"] = (
                float(v) for v in mem.mean(0)
            )
            out["novelty/memory_near_death"] = float(nxt.get(K.MEMORY_NEAR_DEATH)[..., -1, :].mean())
        if K.AGENT_CELL in nxt.keys():
            cells = nxt.get(K.AGENT_CELL).reshape(-1, 3)
            xy, counts = cells[:, :2].unique(dim=0, return_counts=True)
            for (x, y), n in zip(xy.tolist(), counts.tolist()):
                self.visits[(x, y)] = self.visits.get((x, y), 0) + n
            self.cells.update(map(tuple, xy.tolist()))
            self.rooms.update(cells[:, 2].unique().tolist())
            out["train/cells_visited"] = float(len(self.cells))
            out["train/rooms_visited"] = float(len(self.rooms))
        if K.RAM_CELL in nxt.keys():
            ram = nxt.get(K.RAM_CELL).reshape(-1, nxt.get(K.RAM_CELL).shape[-1])
            cells = ram[:, :3]
            self.cells.update(map(tuple, cells.unique(dim=0).tolist()))
            binned = torch.stack([cells[:, 0], cells[:, 1] // CELL_BIN, cells[:, 2] // CELL_BIN], -1)
            _count(self.binned, binned)
            self.rooms.update(cells[:, 0].unique().tolist())
            out["train/rooms_visited"] = float(len(self.rooms))
            out["train/cells_visited"] = float(len(self.cells))
            out["train/binned_cells"] = float(len(self.binned))
            if ram.shape[-1] >= 4 and K.RAM_CELL in batch.keys():
                keys_now = ram[:, 3] & MONTEZUMA_KEY_BITS
                keys_before = (
                    batch.get(K.RAM_CELL).reshape(ram.shape)[:, 3] & MONTEZUMA_KEY_BITS
                )  # the state the step acted in
                self.key_pickups += int(((keys_now & ~keys_before) != 0).sum())
                self.doors_opened += int((_popcount(keys_now) < _popcount(keys_before)).sum())  # a door uses up a key
                out["train/key_pickups"] = float(self.key_pickups)
                out["train/doors_opened"] = float(self.doors_opened)
        return out
