"""``benchmarks/object_novelty.py``: random play's states split by whether the object has left its
start, and how far a trained estimator's novelty tells the two apart."""

import json

import numpy as np
import pytest
from conftest import load_script


def _bench():
    return load_script("benchmarks/object_novelty.py")


def test_auc_counts_the_pairs_a_moved_state_wins_ties_a_half():
    mod = _bench()
    assert mod.auc(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == 1.0
    assert mod.auc(np.array([1.0]), np.array([2.0, 3.0])) == 0.0
    # 2 beats 1 and ties 2 (1.5 of 3), 0 beats none (0 of 3): 1.5 of the 6 pairs
    assert mod.auc(np.array([2.0, 0.0]), np.array([1.0, 2.0, 5.0])) == pytest.approx(1.5 / 6)
    with pytest.raises(ValueError, match="states of both kinds"):
        mod.auc(np.array([]), np.array([1.0]))


def test_measure_by_hand():
    mod = _bench()
    probe = {"away": np.array([0.0, 0.01, 0.03, 0.05]), "moved": np.array([False, False, True, True])}
    scores = np.array([1.0, 2.0, 4.0, 3.0])
    got = mod.measure(scores, probe)
    assert got["auc"] == 1.0
    assert got["excess"] == pytest.approx((3.5 - 1.5) / 0.5)  # the unmoved states' population std is 0.5
    assert got["rank_correlation"] == pytest.approx(0.8)  # ranks of B: 1 2 4 3 against 1 2 3 4


@pytest.mark.parametrize(
    "env_name, episodes, steps, info_key, dim",
    [
        ("fetch_pick_and_place", 3, 50, "object_displacement", 31),
        ("hand_manipulate_block", 1, 100, "object_rotation", 75),
    ],
)
def test_the_probe_measures_the_object_as_the_grids_metrics_do(env_name, episodes, steps, info_key, dim):
    """The probe's distance from the start (Fetch: metres; Hand: the block's turn), per state, peaks
    in each episode at the env's own running maximum (the grid's moved and turned tests), and the
    moved states are those past 2 cm (Hand: a quarter turn)."""
    from torchrl_adventurer.envs.robotics import make_robotics_gym
    from torchrl_adventurer.metrics import OBJECT_MOVED, OBJECT_TURNED

    mod = _bench()
    probe = mod.probe_states(env_name, episodes)
    assert probe["observation"].shape == (episodes * steps, dim) and probe["observation"].dtype == np.float32
    env = make_robotics_gym(env_name)
    for i in range(episodes):
        env.reset(seed=mod.SEED + i)
        env.action_space.seed(mod.SEED + i)
        for _ in range(steps - 1):  # the probe keeps the states each action is taken in, not the last step's result
            _, _, _, _, info = env.step(env.action_space.sample())
        # the flat observation is float32: a turn read from it is within 1e-3 rad of the env's float64 one
        tol = 1e-6 if env.fetch else 1e-3
        away = probe["away"][steps * i : steps * (i + 1)]
        assert away.max() == pytest.approx(float(info[info_key]), abs=tol) and away[0] <= tol  # the start: 0
    fetch = env.fetch
    env.close()
    assert probe["away"].max() > (0.05 if fetch else 0.5)  # random play moves the object (turns the block)
    np.testing.assert_array_equal(probe["moved"], probe["away"] > (OBJECT_MOVED if fetch else float(OBJECT_TURNED)))
    if fetch:
        assert probe["moved"].any()
        lower = mod.probe_states(env_name, episodes, threshold=0.01)  # the same states, another threshold
        np.testing.assert_array_equal(lower["away"], probe["away"])
        np.testing.assert_array_equal(lower["moved"], probe["away"] > 0.01)
        assert lower["threshold"] == 0.01 and probe["threshold"] == OBJECT_MOVED


def test_a_probe_without_moved_states_names_the_fix(capsys):
    mod = _bench()
    with pytest.raises(SystemExit):
        mod.main(["--episodes", "2", "--threshold", "10", "--methods", "adventurer"])  # no object goes 10 m
    assert "gave no moved state: play more episodes or move --threshold" in capsys.readouterr().err


def test_a_fetch_runs_estimator_is_read_from_its_checkpoint(tmp_path, capsys):
    from torchrl_adventurer.trainers.adventurer import main

    mod = _bench()
    run = tmp_path / "fetch_pick_and_place" / "adventurer" / "seed0"
    small = ['novelty_kwargs={"latent_dim": 8, "hidden": 32}', "obs_norm_warmup=16", "progress=false"]
    args = ["env=fetch_pick_and_place", "novelty=bigan", "rollout_steps=16", "num_envs=2", "total_frames=64"]
    main([*args, *small, "pictures=false", "eval_every=0", f"output_dir={run}"])
    out = tmp_path / "novelty.json"
    argv = ["--root", str(tmp_path), "--methods", "adventurer", "--episodes", "24", "--json", str(out)]
    res = mod.main([*argv, "--frames", "64"])
    got = res["methods"]["adventurer"]["per_seed"]["seed0"]
    assert got["frames"] == 64 and 0.0 <= got["auc"] <= 1.0 and np.isfinite(got["excess"])
    assert 0 < res["moved_states"] < res["states"] == 24 * 50
    assert json.loads(out.read_text()) == res
    assert mod.main([*argv, "--frames", "128"])["methods"] == {}  # a run short of --frames is left out
    assert "left out seed0 (fewer than 128 frames)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        mod.main(["--root", str(tmp_path), "--methods", "ppo", "--episodes", "2"])  # no such run
    # a run of an older version recorded the then-default adaptive-share rule beside a fixed share: still read
    from torchrl_adventurer.plotting import finished_estimators

    config = json.loads((run / "config.json").read_text())
    assert config["memory_probability"] != "auto"
    (run / "config.json").write_text(json.dumps({**config, "memory_share_rule": "new_states"}))
    done, short = finished_estimators(run.parent, 64)
    assert list(done) == ["seed0"] and done["seed0"][0] == 64 and short == []
