"""The exploration grid end to end on MiniGrid: every arm runs (``run --quick``),
``aggregate`` reads the task's exploration metrics and draws the curves."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _exploration():
    spec = importlib.util.spec_from_file_location("exploration", ROOT / "benchmarks" / "exploration.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_arm_runs_on_minigrid_and_aggregates(tmp_path, capsys):
    mod = _exploration()
    status = mod.main(["run", "--quick", "--env", "multiroom", "--seeds", "0", "--root", str(tmp_path)])
    assert status == {f"{m}/seed0": "ran" for m in mod.METHODS}
    # a finished grid is not run again
    assert set(mod.main(["run", "--quick", "--env", "multiroom", "--seeds", "0", "--root", str(tmp_path)]).values()) == {"done"}
    cfg = json.loads((mod.run_dir(tmp_path, "multiroom", "adventurer_reset", 0) / "config.json").read_text())
    assert cfg["novelty"] == "bigan" and cfg["resettable"] and cfg["intrinsic_norm"] == "rnd"
    assert json.loads((mod.run_dir(tmp_path, "multiroom", "random", 0) / "config.json").read_text())["policy"] == "random"

    out = tmp_path / "multiroom.json"
    capsys.readouterr()
    res = mod.main(["aggregate", "--env", "multiroom", "--root", str(tmp_path), "--out", str(out)])
    assert set(res) == set(mod.METHODS)
    for method, r in res.items():
        assert r["seeds"] == 1 and r["frames"] >= 2048, method
        for metric in ("train/success_rate", "train/cells_visited", "train/rooms_visited"):
            assert len(r[metric]["per_seed"]) == 1 and r[metric]["ci_low"] <= r[metric]["iqm"] <= r[metric]["ci_high"], (method, metric)
        assert r["train/cells_visited"]["iqm"] >= 1, method
    table = capsys.readouterr().out
    assert "train/success_rate" in table and "| adventurer_reset | 1 |" in table
    assert json.loads(out.read_text()) == res and out.with_suffix(".png").stat().st_size > 10_000
