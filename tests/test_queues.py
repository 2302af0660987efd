"""The committed grid queues (results/exploration/queue*.txt): every cell is one the lanes can run.

A lane that pops a malformed cell logs it as FAILED and goes on, so a typo in a queue costs nothing but
the cell, found hours later. These tests read each cell as scripts/run_grid.sh does and build the run
it would start: the recipe's overrides (``PPOConfig`` rejects an unknown key, value or task), the arm
(``exploration.METHODS``), or for a ``reference:`` cell the implementation and a registered gym id.
"""

from pathlib import Path

import gymnasium as gym
import gymnasium_robotics
import pytest
from conftest import load_script

from torchrl_adventurer.config import parse_overrides

ROOT = Path(__file__).resolve().parents[1]
QUEUES = sorted((ROOT / "results" / "exploration").glob("queue*.txt"))
gym.register_envs(gymnasium_robotics)


def cells(queue: Path) -> list[str]:
    """A queue's cells as scripts/grid_queue.sh pops them: stripped lines, no blanks, no comments."""
    lines = (line.strip() for line in queue.read_text().splitlines())
    return [line for line in lines if line and not line.startswith("#")]


def problem(cell: str, exploration) -> str | None:
    """What keeps a lane from running ``cell`` (``exploration``: benchmarks/exploration.py), or ``None``."""
    fields = cell.split(":")
    if fields[0] == "reference":  # reference:IMPL:ENV_ID:SEED:FRAMES[:extra]
        if len(fields) not in (5, 6):
            return "a reference cell is reference:IMPL:ENV_ID:SEED:FRAMES[:extra]"
        _, impl, env_id, seed, frames, *extra = fields
        if impl not in ("sb3", "ours"):
            return f"implementation {impl!r} is neither sb3 nor ours"
        if env_id not in gym.registry:
            return f"{env_id!r} is not a registered gym id"
        if impl == "sb3" and extra:
            return "an sb3 cell takes no recipe overrides"
        args = [f"env={env_id}", "novelty=none", *(extra[0].split(",") if extra else [])]
    else:  # env:method:seed:frames[:extra]
        if len(fields) not in (4, 5):
            return "a cell is env:method:seed:frames[:extra]"
        env, method, seed, frames, *extra = fields
        if method not in exploration.METHODS:
            return f"unknown method {method!r}"
        args = [f"env={env}", *exploration.arm_args(method, "rnd"), *(extra[0].split(",") if extra else [])]
    if not (seed.isdigit() and frames.isdigit()):
        return f"seed {seed!r} and frames {frames!r} must be whole numbers"
    try:
        parse_overrides([*args, f"seed={seed}", f"total_frames={frames}", "eval_every=0"])
    except ValueError as e:
        return str(e)
    return None


def test_the_check_finds_the_mistakes_a_queue_can_hold():
    exploration = load_script("benchmarks/exploration.py")
    assert problem("multiroom:adventurer_episodic:0:1000000:num_envs=16,collector=async", exploration) is None
    assert problem("reference:sb3:FetchPushDense-v4:0:1000000", exploration) is None
    assert problem("reference:ours:FetchReach-v4:0:1000000:ppo_epochs=4", exploration) is None
    assert "unknown method" in problem("multiroom:adventurer_rest:0:1000000", exploration)
    assert "unknown config key" in problem("multiroom:ppo:0:1000000:num_env=16", exploration)
    assert "whole numbers" in problem("montezuma:ppo:0:262k", exploration)
    assert "not a registered gym id" in problem("reference:sb3:FetchPush-v9:0:1000000", exploration)
    assert "neither sb3 nor ours" in problem("reference:cleanrl:FetchPush-v4:0:1000000", exploration)
    assert problem("not_a_task:ppo:0:1000", exploration) is not None


@pytest.mark.parametrize("queue", QUEUES, ids=[q.name for q in QUEUES])
def test_every_cell_of_a_committed_queue_is_one_a_lane_can_run(queue):
    exploration = load_script("benchmarks/exploration.py")
    found = {cell: problem(cell, exploration) for cell in cells(queue)}
    assert found, f"{queue.name} has no cells"
    assert {c: p for c, p in found.items() if p} == {}


@pytest.mark.parametrize("queue", QUEUES, ids=[q.name for q in QUEUES])
def test_no_committed_queue_names_a_cell_twice(queue):
    # two lanes pop the two copies and run the same cell at once, into one run folder: their checkpoints
    # collide (seen: one lane's rename of checkpoint.pt.tmp failed under the other's)
    seen = cells(queue)
    assert sorted({c for c in seen if seen.count(c) > 1}) == []
