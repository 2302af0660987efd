"""benchmarks/reference_ppo.py: the binning and the comparison of the two PPOs' success curves."""

import json

import pytest
from conftest import load_script


@pytest.fixture(scope="module")
def ref():
    return load_script("benchmarks/reference_ppo.py")


def test_compare_reads_both_kinds_of_run_and_reports_per_window_iqm(ref, tmp_path):
    for seed, wins in ((0, [0, 1]), (1, [1, 1])):
        sb3 = tmp_path / "sb3" / f"seed{seed}"
        sb3.mkdir(parents=True)
        (sb3 / "episodes.csv").write_text(f"5,{wins[0]}\n15,{wins[1]}\n")
        ours = tmp_path / "ours" / f"seed{seed}" / "csv" / "scalars" / "train"
        ours.mkdir(parents=True)
        (ours / "success_rate.csv").write_text(f"10,{wins[0] / 2}\n20,{wins[1] / 2}\n")
    report = ref.compare("FetchReach-v4", tmp_path, 10, tmp_path / "out.json")
    assert report["frames"] == 20
    assert [r[0] for r in report["arms"]["sb3"]["iqm_ci"]] == [0.5, 1.0]
    assert [r[0] for r in report["arms"]["ours"]["iqm_ci"]] == [0.25, 0.5]
    assert report["arms"]["ours"]["last_bin_per_seed"] == [0.5, 0.5]
    assert json.loads((tmp_path / "out.json").read_text())["bin"] == 10 and (tmp_path / "out.png").is_file()
    with pytest.raises(SystemExit, match="no sb3 runs"):
        ref.compare("FetchReach-v4", tmp_path / "empty", 10, tmp_path / "x.json")
    floor = tmp_path / "random.json"
    floor.write_text(json.dumps({"env": "FetchReach-v4", "episodes": 200, "success": 0.005}))
    report = ref.compare("FetchReach-v4", tmp_path, 10, tmp_path / "out.json", floor=floor)
    assert report["random_floor"]["success"] == 0.005  # recorded beside the arms (and drawn)
    floor.write_text(json.dumps({"success": 0.005}))
    with pytest.raises(SystemExit, match="not the JSON of `reference_ppo.py random`"):
        ref.compare("FetchReach-v4", tmp_path, 10, tmp_path / "out.json", floor=floor)


def test_compare_takes_several_of_our_arms_and_records_their_settings(ref, tmp_path):
    (tmp_path / "sb3" / "seed0").mkdir(parents=True)
    (tmp_path / "sb3" / "seed0" / "episodes.csv").write_text("5,0\n15,1\n")
    arms = {}
    for label, epochs, wins in (("a", 4, "0"), ("b", 10, "1")):
        run = tmp_path / label / "seed0"
        (run / "csv" / "scalars" / "train").mkdir(parents=True)
        (run / "csv" / "scalars" / "train" / "success_rate.csv").write_text(f"10,{wins}\n20,{wins}\n")
        (run / "config.json").write_text(json.dumps({"ppo_epochs": epochs, "gamma_ext": 0.99, "seed": 0}))
        arms[label] = tmp_path / label
    report = ref.compare("FetchReach-v4", tmp_path, 10, tmp_path / "out.json", ours=arms)
    assert list(report["arms"]) == ["sb3", "a", "b"]
    assert [r[0] for r in report["arms"]["b"]["iqm_ci"]] == [1.0, 1.0]
    assert report["arms"]["a"]["settings"] == {"ppo_epochs": 4, "gamma_ext": 0.99}  # recipe settings, not the seed
    with pytest.raises(SystemExit, match="no c runs under"):
        ref.compare("FetchReach-v4", tmp_path, 10, tmp_path / "x.json", ours={"c": tmp_path / "c"})


def test_a_finished_seed_is_exported_once_and_then_skipped(ref, tmp_path, monkeypatch):
    def never(*args):
        raise AssertionError("a finished seed ran again")

    monkeypatch.setattr(ref, "run_sb3", never)
    monkeypatch.setattr(ref, "run_ours", never)
    out, export = tmp_path / "runs", tmp_path / "export"
    sb3 = out / "FetchReach-v4" / "sb3" / "seed0"
    sb3.mkdir(parents=True)
    (sb3 / "episodes.csv").write_text("50,0\n100,1\n")
    (sb3 / "run.json").write_text(json.dumps({"frames": 100}))
    ours = out / "FetchReach-v4" / "ours" / "seed0"
    (ours / "csv" / "scalars" / "time").mkdir(parents=True)
    (ours / "csv" / "scalars" / "time" / "sps.csv").write_text("64,900.0\n128,950.0\n")
    (ours / "checkpoint.pt").write_bytes(b"not exported")
    for impl in ("sb3", "ours"):
        assert ref.run_cell(impl, "FetchReach-v4", 100, 0, out, export, []) == "done"
        assert ref.run_cell(impl, "FetchReach-v4", 100, 0, out, export, []) == "exported"
    assert (export / "FetchReach-v4" / "sb3" / "seed0" / "episodes.csv").read_text() == "50,0\n100,1\n"
    assert ref.frames_done(export / "FetchReach-v4" / "ours" / "seed0", "ours") == 128
    assert not (export / "FetchReach-v4" / "ours" / "seed0" / "checkpoint.pt").exists()
    # an unfinished seed runs again (no run.json yet; run_sb3 resumes from its own checkpoint), ours from its checkpoint
    (sb3 / "run.json").unlink()
    with pytest.raises(AssertionError, match="ran again"):
        ref.run_cell("sb3", "FetchReach-v4", 100, 0, out, None, [])
    assert ref.run_cell("ours", "FetchReach-v4", 128, 0, out, None, []) == "done"
    with pytest.raises(AssertionError, match="ran again"):
        ref.run_cell("ours", "FetchReach-v4", 129, 0, out, None, [])


def test_our_unfinished_seed_resumes_from_its_checkpoint(ref, tmp_path, monkeypatch):
    commands = []
    monkeypatch.setattr(ref.subprocess, "run", lambda cmd, **kw: commands.append(cmd))
    ref.run_ours("FetchReach-v4", 1000, 0, tmp_path, ["num_envs=2"])
    (tmp_path / "ours" / "seed0").mkdir(parents=True)
    (tmp_path / "ours" / "seed0" / "checkpoint.pt").write_bytes(b"")
    ref.run_ours("FetchReach-v4", 1000, 0, tmp_path, ["num_envs=2"])
    assert not any(a.startswith("resume=") for a in commands[0])
    assert commands[1][-1] == f"resume={tmp_path / 'ours' / 'seed0' / 'checkpoint.pt'}" and "num_envs=2" in commands[1]


def test_an_sb3_resume_keeps_the_episodes_its_checkpoint_logged_and_refuses_another_run(ref, tmp_path):
    log = tmp_path / "episodes.csv"
    log.write_text("50,0.0\n100,1.0\n150,0.0\n")  # the last row was logged after the checkpoint
    ref.keep_episodes_upto(log, 2)
    assert log.read_text() == "50,0.0\n100,1.0\n"
    with pytest.raises(SystemExit, match="has 2 episodes but its checkpoint logged 3"):
        ref.keep_episodes_upto(log, 3)
    ref.keep_episodes_upto(tmp_path / "none.csv", 0)  # a checkpoint before the first episode ended
    with pytest.raises(SystemExit, match="missing but its checkpoint logged 1"):
        ref.keep_episodes_upto(tmp_path / "none.csv", 1)
    assert ref.sb3_checkpoint(tmp_path, "FetchReach-v4", 0) is None
    state = {"env": "FetchReach-v4", "seed": 0, "num_timesteps": 51200, "episodes": 2, "resumed_at": []}
    (tmp_path / "checkpoint.json").write_text(json.dumps(state))
    assert ref.sb3_checkpoint(tmp_path, "FetchReach-v4", 0)["num_timesteps"] == 51200
    with pytest.raises(SystemExit, match="is of FetchReach-v4 seed 0, not FetchPush-v4 seed 0: delete"):
        ref.sb3_checkpoint(tmp_path, "FetchPush-v4", 0)
