"""``benchmarks/layout_novelty.py``: the views of a new layout grouped by room, and the
start-room contrast computed from them."""

import minigrid  # noqa: F401  (a test extra, pyproject.toml: required, not skipped)
import numpy as np
import pytest
import torch
from conftest import load_script


def _bench():
    return load_script("benchmarks/layout_novelty.py")


class _ByOrder:
    """Scores each view by its position in the batch, so a score names the view."""

    def score(self, views: torch.Tensor) -> torch.Tensor:
        assert views.dtype == torch.uint8 and views.shape[1:] == (3, 28, 28)
        return torch.arange(views.shape[0], dtype=torch.float32)


def test_room_scores_cover_every_free_cell_in_four_directions_grouped_by_room():
    from torchrl_adventurer.envs.minigrid import make_minigrid_gym
    from torchrl_adventurer.maps import reachable_cells

    mod = _bench()
    seed = mod.LAYOUT_SEED
    scores = mod.room_scores(_ByOrder(), mod.layout_views(seed))
    env = make_minigrid_gym("multiroom", layout_seed=seed)
    env.reset()
    u = env.unwrapped
    cells = [c for c in sorted(reachable_cells(u)) if u.grid.get(*c) is None or u.grid.get(*c).can_overlap()]
    assert sorted(scores) == list(range(len(u.rooms))) == [0, 1, 2, 3]  # MultiRoom-N4: 4 rooms
    assert sorted(np.concatenate(list(scores.values())).tolist()) == list(range(4 * len(cells)))  # each view once
    goal = next(c for c in cells if u.grid.get(*c) is not None and u.grid.get(*c).type == "goal")
    for room, cell in ((0, tuple(int(v) for v in u.agent_pos)), (3, goal)):  # the start in room 0, the goal in the last
        i = cells.index(cell)
        assert set(range(4 * i, 4 * i + 4)) <= set(scores[room].tolist()), room
    env.close()


def test_excess_and_rank_correlation_by_hand():
    mod = _bench()
    scores = {0: np.array([1.0, 2.0, 3.0]), 1: np.array([4.0, 4.0]), 2: np.array([2.0])}
    sd = np.sqrt(2 / 3)  # the start room's (population) std
    assert mod.excess(scores) == pytest.approx({1: 2.0 / sd, 2: 0.0})
    assert mod.room_rank_correlation(
        {0: np.array([0.1, 0.2]), 1: np.array([0.5]), 2: np.array([0.9, 1.0])}
    ) == pytest.approx(np.corrcoef([1.5, 1.5, 3, 4.5, 4.5], [1, 2, 3, 4, 5])[0, 1])  # tied room ranks
