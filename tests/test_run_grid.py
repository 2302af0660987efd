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


def _claim(root: Path, lane: str, cell: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "scripts/grid_queue.sh", "claim", str(root), lane, cell], cwd=ROOT, capture_output=True, text=True
    )


def test_a_lane_does_not_claim_the_cell_the_other_lane_runs(tmp_path):
    """A queue that named a cell twice once had both lanes run it into one folder at once (their checkpoint renames
    collided). A lane claims its cell before it runs it; the claim is refused while another lane's running file
    names that cell, and the lane drops its copy."""
    cell, other = "fetch_pick_and_place:ppo:1:1000000", "fetch_pick_and_place:ppo:2:1000000"
    assert _claim(tmp_path, "B", cell).returncode == 0
    assert (tmp_path / "running_B").read_text() == cell + "\n"
    refused = _claim(tmp_path, "A", cell)
    assert refused.returncode == 1 and f"skip {cell}: lane B runs it" in refused.stderr
    assert not (tmp_path / "running_A").exists()
    assert _claim(tmp_path, "A", other).returncode == 0  # another cell is A's
    assert _claim(tmp_path, "B", cell).returncode == 0  # a lane's own cell (resumed after a kill) stays its own
    (tmp_path / "running_B").unlink()  # B's cell ended: A may take it
    assert _claim(tmp_path, "A", cell).returncode == 0 and (tmp_path / "running_A").read_text() == cell + "\n"
    missing = _claim(tmp_path / "none", "A", cell)
    assert missing.returncode == 2 and "none does not exist" in missing.stderr
    assert _claim(tmp_path, "A", "").returncode == 2


def test_a_lane_on_a_queue_and_a_lane_on_a_list_each_run_and_export_their_cells(tmp_path):
    """The script end to end, on two tiny random-policy cells: lane A takes its cell from a queue file, lane B
    from its list; each runs in a frozen worktree of HEAD and is exported; the worktree is removed afterwards.
    Lane B also runs a reference cell (our plain PPO on FetchReach, reference_ppo.py's), twice: the second
    finds it exported. Lane A finds the cell it ran when it was killed in running_A and runs it before its queue.
    (Two lanes on one queue are two pops of one file, tested above.)"""
    tiny = "num_envs=2,rollout_steps=64,pictures=false"
    reference = f"reference:ours:FetchReach-v4:0:128:{tiny}"
    queue = tmp_path / "queue.txt"
    queue.write_text(f"# lane A's\nmultiroom:random:0:128:{tiny}\n")
    env = {
        **os.environ,
        "RUN_GRID_ROOT": str(tmp_path / "runs"),
        "RUN_GRID_EXPORT": str(tmp_path / "export"),
        "RUN_GRID_REFERENCE_EXPORT": str(tmp_path / "reference"),
        "RUN_GRID_NICE": "0",
    }
    killed = f"multiroom:random:2:128:{tiny}"
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "running_A").write_text(killed + "\n")
    trees = subprocess.run(["git", "worktree", "list"], cwd=ROOT, capture_output=True, text=True).stdout
    run = subprocess.run(
        ["bash", "scripts/run_grid.sh", f"@{queue}", f"multiroom:random:1:128:{tiny} {reference} {reference}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    logs = {name: (tmp_path / "runs" / f"lane_{name}.log").read_text() for name in "AB"}
    assert run.returncode == 0, (run.stderr[-2000:], logs)
    assert queue.read_text() == "# lane A's\n"
    starts = {
        n: [line.split(" start ")[1] for line in log.splitlines() if " start " in line] for n, log in logs.items()
    }
    assert starts == {
        "A": [killed, f"multiroom:random:0:128:{tiny}"],
        "B": [f"multiroom:random:1:128:{tiny}", reference, reference],
    }
    assert "FAILED" not in logs["A"] + logs["B"]
    statuses = [line for line in logs["B"].splitlines() if line.startswith('{"ours/')]
    assert statuses == ['{"ours/FetchReach-v4/seed0": "ran"}', '{"ours/FetchReach-v4/seed0": "exported"}']
    ours = tmp_path / "reference" / "FetchReach-v4" / "ours" / "seed0"
    assert json.loads((ours / "config.json").read_text())["novelty"] == "none"
    assert (ours / "csv" / "scalars" / "train" / "success_rate.csv").read_text().startswith("128,")  # one batch
    assert not (ours / "checkpoint.pt").exists()
    assert not list((tmp_path / "runs").glob("running_*"))  # no lane is running a cell any more
    for seed in (0, 1, 2):
        cfg = json.loads((tmp_path / "export" / "multiroom" / "random" / f"seed{seed}" / "config.json").read_text())
        assert cfg["seed"] == seed and cfg["policy"] == "random" and cfg["num_envs"] == 2 and cfg["eval_every"] == 0
    assert subprocess.run(["git", "worktree", "list"], cwd=ROOT, capture_output=True, text=True).stdout == trees
