"""Reading run folders: curves up to a budget, labels, and the exploration aggregate."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from torchrl_adventurer.checkpoint import save_checkpoint
from torchrl_adventurer.plotting import _label, plot_runs, read_scalar

ROOT = Path(__file__).resolve().parents[1]


def _fake_run(path: Path, frames: list[int], cells: list[float], **config) -> Path:
    for metric, values in {"time/sps": [300.0] * len(frames), "train/binned_cells": cells, "train/rooms_visited": [1.0] * len(frames)}.items():
        f = path / "csv" / "scalars" / f"{metric}.csv"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text("".join(f"{n},{v}\n" for n, v in zip(frames, values)))
    (path / "config.json").write_text(json.dumps({"env": "montezuma", **config}))
    return path


def _exploration():
    spec = importlib.util.spec_from_file_location("exploration", ROOT / "benchmarks" / "exploration.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_read_scalar_stops_at_max_frames(tmp_path):
    run = _fake_run(tmp_path, [1024, 2048, 3072], [10.0, 20.0, 30.0])
    assert read_scalar(run, "train/binned_cells").tolist() == [[1024, 10], [2048, 20], [3072, 30]]
    assert read_scalar(run, "train/binned_cells", max_frames=2048).tolist() == [[1024, 10], [2048, 20]]
    assert read_scalar(run, "never/logged").shape == (0, 2)


def test_resettable_runs_get_their_own_curve(tmp_path):
    a = _fake_run(tmp_path / "a", [1, 2], [1.0, 2.0], novelty="bigan", resettable=False)
    b = _fake_run(tmp_path / "b", [1, 2], [1.0, 2.0], novelty="bigan", resettable=True)
    assert _label(a) == "montezuma / ppo + bigan" and _label(b) == "montezuma / ppo + bigan / resettable"
    png = plot_runs([a, b], tmp_path / "c.png", metrics=("train/binned_cells",), max_frames=1)
    assert png.stat().st_size > 5_000


def test_aggregate_at_a_budget_leaves_out_runs_short_of_it(tmp_path):
    mod = _exploration()
    long = [1024 * i for i in range(1, 5)]
    for seed, scale in enumerate([1.0, 2.0, 3.0]):
        _fake_run(mod.run_dir(tmp_path, "montezuma", "ppo", seed), long, [scale * n for n in long], novelty="none")
    _fake_run(mod.run_dir(tmp_path, "montezuma", "adventurer", 0), long[:2], [5.0, 6.0], novelty="bigan")

    final = mod.aggregate(tmp_path, "montezuma")
    assert final["ppo"]["frames"] == 4096 and final["adventurer"]["frames"] == 2048
    assert sorted(final["ppo"]["train/binned_cells"]["per_seed"]) == [4096.0, 8192.0, 12288.0]

    at = mod.aggregate(tmp_path, "montezuma", at=2048)
    assert sorted(at["ppo"]["train/binned_cells"]["per_seed"]) == [2048.0, 4096.0, 6144.0]
    assert at["adventurer"]["seeds"] == 1 and "incomplete" not in at["adventurer"]

    at = mod.aggregate(tmp_path, "montezuma", at=3072)
    assert at["adventurer"] == {"seeds": 0, "frames": 3072, "incomplete": ["seed0"]}
    assert at["ppo"]["train/binned_cells"]["iqm"] == pytest.approx(6144.0)


def test_aggregate_refuses_a_budget_that_is_not_positive(capsys):
    with pytest.raises(SystemExit):
        _exploration().main(["aggregate", "--at-frames", "0"])
    assert "--at-frames must be a positive number of frames" in capsys.readouterr().err


def test_finished_runs_are_exported_and_not_rerun(tmp_path, monkeypatch):
    # a grid spread over machines: the export holds the metrics (no checkpoint),
    # aggregate reads it like run folders, and run() skips what it holds
    mod = _exploration()
    run = _fake_run(mod.run_dir(tmp_path / "runs", "montezuma", "ppo", 0), [1024, 2048], [3.0, 4.0], novelty="none")
    (run / "csv" / "scalars" / "train" / "loss_critic.csv").write_text("1024,0.5\n")
    save_checkpoint({"frames": 2048, "weights": torch.zeros(1000)}, run / "checkpoint.pt")
    export = tmp_path / "export"
    dest = mod.export_run(run, mod.run_dir(export, "montezuma", "ppo", 0), "montezuma")
    kept = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert kept == ["config.json", "csv/scalars/time/sps.csv", "csv/scalars/train/binned_cells.csv", "csv/scalars/train/rooms_visited.csv"]
    assert mod.aggregate(export, "montezuma")["ppo"]["train/binned_cells"]["per_seed"] == [4.0]

    ran = []
    monkeypatch.setattr(mod.subprocess, "run", lambda *a, **k: ran.append(a))
    assert mod.run_one(tmp_path / "runs", "montezuma", "ppo", 0, 2048, [], export=export) == "exported"
    assert mod.run_one(tmp_path / "runs", "montezuma", "ppo", 0, 4096, [], export=export) == "ran" and len(ran) == 1
