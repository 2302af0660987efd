"""scripts/run_grid.sh and its queue (scripts/grid_queue.sh): lanes that take their cells from one shared file."""

import json
import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pop(queue: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "scripts/grid_queue.sh", "pop", str(queue)], cwd=ROOT, capture_output=True, text=True
    )


def test_a_queue_gives_its_cells_in_order_each_once_also_to_two_lanes_at_once(tmp_path):
    queue = tmp_path / "queue.txt"
    queue.write_text("# the fixed layout first\n\nmultiroom:ppo:0:1000000:num_envs=16\n  montezuma:ppo:1:262144\n")
    assert _pop(queue).stdout == "multiroom:ppo:0:1000000:num_envs=16\n"
    assert queue.read_text() == "# the fixed layout first\n\n  montezuma:ppo:1:262144\n"  # comments stay
    assert _pop(queue).stdout == "montezuma:ppo:1:262144\n"
    assert _pop(queue).stdout == "" and _pop(queue).returncode == 0  # empty: nothing, not an error

    # two lanes popping at once take every cell exactly once, a repeated cell twice
    cells = [f"multiroom:ppo:{s}:1000000" for s in range(40)] + ["multiroom:ppo:0:1000000"]
    queue.write_text("\n".join(cells) + "\n")
    loop = f'while c=$(bash scripts/grid_queue.sh pop {queue}) && [ -n "$c" ]; do echo "$c"; done'
    lanes = [subprocess.Popen(["bash", "-c", loop], cwd=ROOT, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    taken = [out.splitlines() for out in (p.communicate(timeout=120)[0] for p in lanes)]
    assert sorted(taken[0] + taken[1]) == sorted(cells) and all(taken)
    assert queue.read_text() == ""

    missing = _pop(tmp_path / "none.txt")
    assert missing.returncode == 2 and "none.txt does not exist" in missing.stderr


def test_two_lanes_share_one_queue_and_export_each_cell(tmp_path):
    """The script end to end, on two tiny random-policy cells: each lane takes a cell from the one queue, runs
    it in a frozen worktree of HEAD and exports it; the worktree is removed afterwards."""
    tiny = "num_envs=2,rollout_steps=64,pictures=false"
    queue = tmp_path / "queue.txt"
    queue.write_text(f"multiroom:random:0:128:{tiny}\nmultiroom:random:1:128:{tiny}\n")
    env = {
        **os.environ,
        "RUN_GRID_ROOT": str(tmp_path / "runs"),
        "RUN_GRID_EXPORT": str(tmp_path / "export"),
        "RUN_GRID_NICE": "0",
    }
    trees = subprocess.run(["git", "worktree", "list"], cwd=ROOT, capture_output=True, text=True).stdout
    run = subprocess.run(
        ["bash", "scripts/run_grid.sh", f"@{queue}", f"@{queue}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    logs = {name: (tmp_path / "runs" / f"lane_{name}.log").read_text() for name in "AB"}
    assert run.returncode == 0, (run.stderr[-2000:], logs)
    assert queue.read_text() == ""
    starts = [line.split(" start ")[1] for log in logs.values() for line in log.splitlines() if " start " in line]
    assert sorted(starts) == [f"multiroom:random:{s}:128:{tiny}" for s in (0, 1)]
    assert "FAILED" not in logs["A"] + logs["B"]
    for seed in (0, 1):
        cfg = json.loads((tmp_path / "export" / "multiroom" / "random" / f"seed{seed}" / "config.json").read_text())
        assert cfg["seed"] == seed and cfg["policy"] == "random" and cfg["num_envs"] == 2 and cfg["eval_every"] == 0
    assert subprocess.run(["git", "worktree", "list"], cwd=ROOT, capture_output=True, text=True).stdout == trees
