"""The exploration grid end to end on MiniGrid: every arm runs (``run --quick``),
``aggregate`` reads the task's exploration metrics and draws the curves."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import load_script

LABELS = {  # what the curves call each arm (env / estimator / resettable, or the random policy)
    "random": "multiroom / random policy",
    "random_reset": "multiroom / random policy / resettable (bigan ranks the memory)",
    "random_reset_rnd": "multiroom / random policy / resettable (rnd ranks the memory)",
    "random_reset_uniform": "multiroom / random policy / resettable (memory drawn uniformly)",
    "ppo": "multiroom / ppo",
    "ppo_rnd": "multiroom / ppo + rnd",
    "adventurer": "multiroom / ppo + bigan",
    "adventurer_reset": "multiroom / ppo + bigan / resettable",
    "ppo_rnd_reset": "multiroom / ppo + rnd / resettable",
    "adventurer_reset_half": "multiroom / ppo + bigan / resettable, 0.5 of resets",
    "rnd_episodic": "multiroom / ppo + rnd x episodic",
    "adventurer_episodic": "multiroom / ppo + bigan x episodic",
    "adventurer_e3b": "multiroom / ppo + bigan x episodic (E3B's embedding)",
    "adventurer_reset_auto": "multiroom / ppo + bigan / resettable, adaptive share of resets (new states)",
    "adventurer_reset_success": "multiroom / ppo + bigan / resettable, adaptive share of resets (success gap)",
    "adventurer_reset_start": "multiroom / ppo + bigan / resettable, adaptive share of resets (start success)",
    "adventurer_reset_learned": "multiroom / ppo + bigan / resettable, adaptive share of resets (goal learned)",
    "adventurer_episodic_reset_learned": (
        "multiroom / ppo + bigan x episodic / resettable, adaptive share of resets (goal learned)"
    ),
    "adventurer_reset_learned_entropy": (
        "multiroom / ppo + bigan, entropy 0.05 / resettable, adaptive share of resets (goal learned)"
    ),
    "adventurer_reset_learned_int_episodic": (
        "multiroom / ppo + bigan, r_i stopped at ends / resettable, adaptive share of resets (goal learned)"
    ),
    "adventurer_reset_learned_int_bootstrap": (
        "multiroom / ppo + bigan, r_i bootstrapped at ends / resettable, adaptive share of resets (goal learned)"
    ),
    "adventurer_reset_explore": (
        "multiroom / ppo + bigan, r_i bootstrapped at ends / resettable, 0.5 of resets, memory's episodes played at "
        "random"
    ),
    "adventurer_reset_explore_memory": (
        "multiroom / ppo + bigan, r_i bootstrapped at ends / resettable, 0.5 of resets, memory's episodes played at "
        "random, memory fed by its own episodes"
    ),
    "ensemble": "multiroom / ppo + bigan+rnd",
    "ensemble_scale": "multiroom / ppo + bigan+rnd (scaled)",
    "adventurer_eq5": "multiroom / ppo + bigan (Eq. 5)",
    "adventurer_eq5_small_beta": "multiroom / ppo + bigan (Eq. 5), beta 0.004",
}
#: the arms the end-to-end test runs (each arm's config is checked without a run below): random play, a
#: resettable arm and an episodic one, so that every kind of curve and metric is drawn (plain PPO's curves are
#: the bonus arms' less the novelty panels; its aggregate is tested on written CSVs below)
RUN = ("random", "adventurer_reset_half", "adventurer_episodic")
AVERAGED = ("train/success_rate", "train/episode_return")  # over a run's last 10 rows; counts are read at the last row


def _exploration():
    return load_script("benchmarks/exploration.py")


def _rows(run: Path, metric: str) -> list[tuple[float, float]]:
    """The CSV a run logged for ``metric``, parsed here (not with ``read_scalar``)."""
    f = run / "csv" / "scalars" / f"{metric}.csv"
    if not f.is_file():
        return []
    return [(float(a), float(b)) for a, b in (line.split(",") for line in f.read_text().splitlines() if line.strip())]


def test_every_arm_is_a_valid_config_with_its_own_curve_label(tmp_path):
    """Each arm's recipe overrides build a config (the arm's keys, the grid's normaliser for estimator arms) and
    its curves get a label of their own (no two arms drawn as one)."""
    import dataclasses

    from torchrl_adventurer.config import parse_overrides
    from torchrl_adventurer.plotting import _label

    mod = _exploration()
    assert set(LABELS) == set(mod.METHODS)
    for method in mod.METHODS:
        cfg = parse_overrides(["env=multiroom", *mod.arm_args(method, "rnd")])
        expected_norm = "eq5" if method.startswith("adventurer_eq5") or cfg.novelty == "none" else "rnd"
        assert cfg.intrinsic_norm == expected_norm, method
        (tmp_path / method).mkdir()
        (tmp_path / method / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
        assert _label(tmp_path / method) == LABELS[method]
    cfg = parse_overrides(["env=multiroom", *mod.arm_args("random_reset", "rnd")])
    assert cfg.policy == "random" and cfg.novelty == "bigan" and cfg.resettable  # the premise's control
    cfg = parse_overrides(["env=multiroom", *mod.arm_args("adventurer_reset", "rnd")])
    assert cfg.novelty == "bigan" and cfg.resettable and cfg.memory_probability == 1.0
    cfg = parse_overrides(["env=multiroom", *mod.arm_args("adventurer_reset_auto", "rnd")])
    assert cfg.resettable and cfg.memory_probability == "auto" and cfg.memory_share_rule == "new_states"
    # a user's memory_probability=auto takes the rule the grids keep; the new_states arm names its own rule
    assert parse_overrides(["resettable=true", "memory_probability=auto"]).memory_share_rule == "goal_learned"
    cfg = parse_overrides(["env=multiroom", *mod.arm_args("adventurer_reset_success", "rnd")])
    assert cfg.memory_probability == "auto" and cfg.memory_share_rule == "success_gap"
    assert parse_overrides(["env=multiroom", *mod.arm_args("ensemble", "rnd")]).novelty == "bigan+rnd"
    cfg = parse_overrides(["env=multiroom", *mod.arm_args("ensemble_scale", "rnd")])
    assert cfg.novelty == "bigan+rnd" and cfg.estimator_kwargs()["standardize"] == "scale"
    assert parse_overrides(["env=multiroom", *mod.arm_args("adventurer_episodic", "rnd")]).episodic == "product"
    cfg = parse_overrides(["env=multiroom", *mod.arm_args("adventurer_episodic_reset_learned", "rnd")])
    assert cfg.episodic == "product" and cfg.resettable and cfg.memory_share_rule == "goal_learned"
    cfg = parse_overrides(["env=multiroom", *mod.arm_args("adventurer_eq5_small_beta", "rnd")])
    assert cfg.intrinsic_norm == "eq5" and cfg.beta == 0.004  # beta makes this arm: not a setting every arm shares
    assert "beta" in mod.ARM_KEYS


def test_the_grid_runs_on_minigrid_and_aggregates(tmp_path, capsys, monkeypatch):
    mod = _exploration()
    run = ["run", "--quick", "--env", "multiroom", "--seeds", "0", "--methods", *RUN, "--root", str(tmp_path)]
    run.append("pictures=false")  # a recipe override: each run's own pictures are the recipe tests' concern
    status = mod.main(run)
    assert status == {f"{m}/seed0": "ran" for m in RUN}
    # a finished grid is not run again
    assert set(mod.main(run).values()) == {"done"}
    cfg = json.loads((mod.run_dir(tmp_path, "multiroom", "adventurer_reset_half", 0) / "config.json").read_text())
    assert cfg["novelty"] == "bigan" and cfg["resettable"] and cfg["memory_probability"] == 0.5
    assert (
        json.loads((mod.run_dir(tmp_path, "multiroom", "random", 0) / "config.json").read_text())["policy"] == "random"
    )

    import matplotlib.figure

    saved, savefig = [], matplotlib.figure.Figure.savefig
    monkeypatch.setattr(
        matplotlib.figure.Figure,
        "savefig",
        lambda self, fname, *a, **k: (saved.append((self, Path(fname))), savefig(self, fname, *a, **k))[1],
    )

    out = tmp_path / "multiroom.json"
    capsys.readouterr()
    res = mod.main(["aggregate", "--env", "multiroom", "--root", str(tmp_path), "--out", str(out)])
    assert set(res) == set(RUN)
    metrics = mod.final_metrics("multiroom")
    assert metrics[:3] == ("train/success_rate", "train/cells_visited", "train/rooms_visited")
    for method, r in res.items():
        run = mod.run_dir(tmp_path, "multiroom", method, 0)
        sps = _rows(run, "time/sps")
        assert r["seeds"] == 1 and r["frames"] == sps[-1][0] >= 2048, method
        for metric in metrics:
            rows = _rows(run, metric)
            if not rows:  # e.g. no episode ended: no return logged, none aggregated
                assert metric not in r and metric != "train/cells_visited", (method, metric)
                continue
            tail = rows[-10:] if metric in AVERAGED else rows[-1:]
            expected = sum(v for _, v in tail) / len(tail)
            got = r[metric]
            # one seed: the IQM is that run's final value and the interval is that point
            assert got["per_seed"] == [pytest.approx(expected)], (method, metric)
            assert (
                got["iqm"] == pytest.approx(expected) and got["ci_low"] == pytest.approx(expected) == got["ci_high"]
            ), (method, metric)
        rows = _rows(run, "train/success_rate")
        assert len(rows) > 1 and rows[-1][0] == sps[-1][0], method
        assert res[method]["train/cells_visited"]["iqm"] >= 1, method
    table = capsys.readouterr().out
    assert "train/success_rate" in table and "| adventurer_reset_half | 1 |" in table
    cells = res["adventurer_episodic"]["train/cells_visited"]
    assert (
        f"| adventurer_episodic | 1 | {res['adventurer_episodic']['train/success_rate']['iqm']:.2f} [" in table
        and f"{cells['iqm']:.2f} [{cells['ci_low']:.2f}, {cells['ci_high']:.2f}]" in table
    )
    assert json.loads(out.read_text()) == res

    # the curves: one panel per metric, one line per arm that logged it, the run's CSV interpolated
    png = out.with_suffix(".png")
    assert png.is_file() and [p for _, p in saved] == [png]
    from torchrl_adventurer.metrics import DIAGNOSTICS

    axes = [ax for ax in saved[0][0].axes if ax.get_visible()]
    assert [ax.get_title() for ax in axes] == [*metrics, *DIAGNOSTICS]
    drawn = 0
    for ax in axes:
        metric = ax.get_title()
        logged = {m: _rows(mod.run_dir(tmp_path, "multiroom", m, 0), metric) for m in RUN}
        lines = {line.get_label(): line for line in ax.get_lines()}
        assert sorted(lines) == sorted(f"{LABELS[m]} (n=1)" for m, rows in logged.items() if rows), metric
        if lines:
            assert sorted(t.get_text() for t in ax.get_legend().get_texts()) == sorted(lines), metric
        for m, rows in logged.items():
            if not rows:
                continue
            x, y = (
                np.asarray(d, float)
                for d in (lines[f"{LABELS[m]} (n=1)"].get_xdata(), lines[f"{LABELS[m]} (n=1)"].get_ydata())
            )
            f, v = np.array(rows).T
            assert x[0] == f[0] and x[-1] == f[-1] and len(x) == (50 if f[-1] > f[0] else 1), (m, metric)
            np.testing.assert_allclose(y, np.interp(x, f, v), err_msg=f"{m} {metric}")
            assert y[0] == pytest.approx(v[0]) and y[-1] == pytest.approx(v[-1]), (m, metric)
            if metric == "train/cells_visited":  # the curve ends at the aggregate's value
                assert y[-1] == pytest.approx(res[m][metric]["iqm"]), m
            drawn += 1
    assert drawn >= 3 * len(RUN)

    # evaluate: each final policy from the env's own starts, logged where aggregate reads it
    evals = mod.main(
        [
            "evaluate",
            "--env",
            "multiroom",
            "--root",
            str(tmp_path),
            "--frames",
            "2048",
            "--episodes-per-env",
            "1",
            "--eval-envs",
            "2",
            "--export",
            "",
        ]
    )
    assert sorted(evals) == sorted(f"{m}/seed0" for m in RUN)
    assert (
        mod.main(["evaluate", "--env", "multiroom", "--root", str(tmp_path), "--frames", "4096", "--export", ""]) == {}
    )  # unfinished: skipped
    evaluated = mod.main(["aggregate", "--env", "multiroom", "--root", str(tmp_path), "--out", str(out)])
    for method, e in evals.items():
        method = method.split("/")[0]
        # 2 episodes: 0, 1 or 2 successes; MultiRoom-N4-S5 caps an episode at 80 steps, and only an episode that
        # reached the goal ends before the cap, so the mean length is (80 * failures + successes' lengths) / 2
        successes = 2 * e["eval/start_success"]
        assert e["episodes"] == 2 and successes in (0.0, 1.0, 2.0), (method, e)
        lengths = 2 * e["eval/start_episode_length"]
        assert lengths == int(lengths), (method, e)  # a sum of whole episode lengths
        failed = 80 * (2 - successes)
        assert failed + successes <= lengths <= failed + 79 * successes, (method, e)
        run = mod.run_dir(tmp_path, "multiroom", method, 0)
        assert _rows(run, "eval/start_success") == [(res[method]["frames"], pytest.approx(e["eval/start_success"]))]
        for metric in mod.START_EVAL:
            assert evaluated[method][metric]["per_seed"] == [pytest.approx(e[metric])], (method, metric)
        assert {k: v for k, v in evaluated[method].items() if k not in mod.START_EVAL} == res[method], method
    assert "eval/start_success" in capsys.readouterr().out
    # --methods: the aggregate and its curves of those arms alone (a figure of a few arms out of a grid's many)
    some = tmp_path / "some.json"
    picked = mod.main(
        ["aggregate", "--env", "multiroom", "--root", str(tmp_path), "--out", str(some), "--methods", RUN[0]]
    )
    assert list(picked) == [RUN[0]] and picked[RUN[0]] == evaluated[RUN[0]] and some.with_suffix(".png").is_file()


def test_first_episodes_takes_each_envs_first_episodes(capsys):
    """Each env's first episodes, not every episode that ended: a run of short
    successful episodes must not outweigh an env's one long failure."""
    import torch

    mod = _exploration()
    done = torch.tensor([[0, 1, 0, 1, 1, 0], [0, 0, 0, 0, 1, 0]], dtype=torch.bool)
    success = torch.tensor([[0, 1, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0]], dtype=torch.bool)
    s, length = mod.first_episodes(done, success, 1)
    assert s.tolist() == [[True], [False]] and length.tolist() == [[2], [5]]
    s, length = mod.first_episodes(done[:1], success[:1], 3)
    assert s.tolist() == [[True, False, True]] and length.tolist() == [[2, 2, 1]]
    with pytest.raises(ValueError, match="fewer than the 2 asked for"):
        mod.first_episodes(done, success, 2)
    for flag in ("--episodes-per-env", "--eval-envs"):
        with pytest.raises(SystemExit):
            mod.main(["evaluate", "--env", "multiroom", flag, "0"])
        assert f"{flag} must be positive, got 0" in capsys.readouterr().err


def test_aggregate_records_when_each_seed_first_passed_half_success(tmp_path):
    """The first frame each seed's training success passed 0.5 (not reached: None), read as
    the runs stood at ``at``, and the README's table that prints it beside per-seed values."""
    mod = _exploration()
    logged = {
        0: [(1024, 0.0), (2048, 0.5), (3072, 0.9), (4096, 0.1)],
        1: [(1024, 0.0), (2048, 0.2), (3072, 0.3), (4096, 0.6)],
    }
    for seed, rows in logged.items():
        run = mod.run_dir(tmp_path, "multiroom", "ppo", seed)
        for metric, values in (("train/success_rate", rows), ("time/sps", [(f, 100.0) for f, _ in rows])):
            (run / "csv" / "scalars" / metric).parent.mkdir(parents=True, exist_ok=True)
            (run / "csv" / "scalars" / f"{metric}.csv").write_text("".join(f"{f},{v}\n" for f, v in values))
    res = mod.aggregate(tmp_path, "multiroom")
    # a seed's final success: the mean of its last (up to) 10 rows; the IQM of 2 seeds drops none: their mean
    success = res["ppo"]["train/success_rate"]
    assert success["per_seed"] == [pytest.approx(1.5 / 4), pytest.approx(1.1 / 4)]
    assert success["iqm"] == pytest.approx((1.5 / 4 + 1.1 / 4) / 2)
    assert 1.1 / 4 - 1e-9 <= success["ci_low"] < success["iqm"] < success["ci_high"] <= 1.5 / 4 + 1e-9
    at = mod.aggregate(tmp_path, "multiroom", at=2048)["ppo"]["train/success_rate"]  # rows up to 2048 frames
    assert at["per_seed"] == [pytest.approx(0.25), pytest.approx(0.1)] and at["iqm"] == pytest.approx(0.175)
    assert res["ppo"]["first_success_above_half"] == [3072, 4096]  # 0.5 itself is not above half
    assert mod.aggregate(tmp_path, "multiroom", at=3072)["ppo"]["first_success_above_half"] == [3072, None]
    table = mod.markdown_table(res, "multiroom").splitlines()
    assert table[0].endswith("| train/success_rate, per seed | first frame with train/success_rate > 0.5, per seed |")
    assert table[2].startswith("| ppo | 2 | ") and table[2].endswith(
        "| 0.38, 0.28 | 3k, 4k |"
    )  # last-10 means: 1.5 / 4, 1.1 / 4
    assert "train/success_rate" not in mod.markdown_table(
        mod.aggregate(tmp_path, "montezuma"), "montezuma"
    )  # nothing there: no rows
    # frames to a success level (Fetch's 0.4): seed 1 never passes 0.55 and counts as its budget, 4096 frames
    block = mod.aggregate(tmp_path, "multiroom", success_level=0.55)["ppo"]["first_success_above"]
    assert block["per_seed"] == [3072, 4096] and block["never"] == 0
    block = mod.aggregate(tmp_path, "multiroom", success_level=0.7)["ppo"]["first_success_above"]
    assert block["per_seed"] == [3072, None] and block["never"] == 1
    assert block["frames"]["iqm"] == pytest.approx((3072 + 4096) / 2)
    table = mod.markdown_table(mod.aggregate(tmp_path, "multiroom", success_level=0.7), "multiroom").splitlines()
    assert table[0].endswith("| frames to train/success_rate > 0.7 (never: the budget) |")
    assert table[2].endswith("| 3k, 4k | 4k [3k, 4k], never in 1 of 2 |")


def test_windows_gives_each_runs_metric_window_by_window(tmp_path, capsys):
    """``windows``: a run's logged batches averaged in each window of frames, per method and seed,
    printed and written as JSON; a metric never logged or a run not there is named, not skipped."""
    mod = _exploration()
    logged = {0: [(1024, 0.0), (2048, 0.5), (3072, 1.0), (4096, 1.0), (4200, 0.0)], 1: [(2048, 0.2), (4096, 0.4)]}
    for seed, rows in logged.items():
        f = mod.run_dir(tmp_path, "fetch_pick_and_place", "ppo", seed) / "csv" / "scalars" / "train" / "moved.csv"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text("".join(f"{a},{b}\n" for a, b in rows))
    out = tmp_path / "w.json"
    argv = [
        "windows",
        "--env",
        "fetch_pick_and_place",
        "--root",
        str(tmp_path),
        "--methods",
        "ppo",
        "--seeds",
        "0",
        "1",
    ]
    res = mod.main([*argv, "--metric", "train/moved", "--window", "2048", "--out", str(out)])
    # seed 0: (0, 2048] holds 0.0 and 0.5; (2048, 4096] 1.0 and 1.0; the 104 frames past 4096 join the last window
    assert res["runs"] == {"ppo/seed0": [0.25, 2 / 3], "ppo/seed1": [0.2, 0.4]}
    assert json.loads(out.read_text()) == res and res["metric"] == "train/moved" and res["window"] == 2048
    assert "ppo/seed0: 0k 0.250  2k 0.667" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="never logged 'train/other'"):
        mod.main([*argv, "--metric", "train/other"])
    with pytest.raises(SystemExit, match="no run folder for ppo/seed2"):
        mod.main([*argv[:-2], "2", "--metric", "train/moved"])


def test_export_copies_the_finished_runs_again_with_what_export_keeps(tmp_path):
    """``export``: the finished runs' config and kept CSVs (Fetch's gripper cells among them), not a
    run short of ``--frames`` nor a metric outside :func:`exported_metrics`."""
    mod = _exploration()
    root, dest = tmp_path / "lanes", tmp_path / "export"
    for seed, last in ((0, 4096), (1, 2048)):
        run = mod.run_dir(root, "fetch_pick_and_place", "ppo", seed)
        for metric in ("time/sps", "train/gripper_cells", "train/unkept"):
            (run / "csv" / "scalars" / metric).parent.mkdir(parents=True, exist_ok=True)
            (run / "csv" / "scalars" / f"{metric}.csv").write_text(f"2048,1.0\n{last},2.0\n")
        (run / "config.json").write_text(json.dumps({"seed": seed, "total_frames": 4096}))
    argv = ["export", "--env", "fetch_pick_and_place", "--methods", "ppo", "--frames", "4096"]
    copied = mod.main([*argv, "--root", str(root), "--export", str(dest)])
    assert list(copied) == ["ppo/seed0"]
    kept = mod.run_dir(dest, "fetch_pick_and_place", "ppo", 0)
    assert (kept / "csv" / "scalars" / "train" / "gripper_cells.csv").read_text() == "2048,1.0\n4096,2.0\n"
    assert not (kept / "csv" / "scalars" / "train" / "unkept.csv").exists()
    assert json.loads((kept / "config.json").read_text()) == {"seed": 0, "total_frames": 4096}
    assert not mod.run_dir(dest, "fetch_pick_and_place", "ppo", 1).exists()  # 2048 frames: not finished
    # a low --frames does not export a run short of its own budget
    assert list(mod.main([*argv[:-1], "1024", "--root", str(root), "--export", str(tmp_path / "again")])) == [
        "ppo/seed0"
    ]


def test_aggregate_names_the_settings_the_arms_do_not_share(tmp_path):
    """An arm run at another batch size (8 envs x 128 beside 16 x 128: twice the updates
    per frame) is reported, in the aggregate and under the table; the keys that make an arm
    (novelty, resettable), where a run ran, the novelty settings of arms without an
    estimator and older configs' encoding of "none" are not differences."""
    mod = _exploration()
    base = {
        "env": "multiroom",
        "num_envs": 16,
        "rollout_steps": 128,
        "lr": 2.5e-4,
        "max_episode_steps": None,
        "novelty": "none",
        "policy": "ppo",
        "intrinsic_norm": "eq5",
    }
    configs = {
        ("random", 0): {
            **base,
            "policy": "random",
            "output_dir": "a",
            "max_episode_steps": 0,
        },  # 0: "none" before 5d0cb98
        ("ppo", 0): {**base, "output_dir": "b", "seed": 0},
        ("ppo", 1): {**base, "output_dir": "c", "seed": 1, "resume": "c/checkpoint.pt"},
        ("ppo_rnd", 0): {**base, "novelty": "rnd", "intrinsic_norm": "rnd"},
        ("adventurer_reset", 0): {
            **base,
            "novelty": "bigan",
            "resettable": True,
            "intrinsic_norm": "rnd",
            "num_envs": 8,
        },
        ("adventurer_reset", 1): {
            **base,
            "novelty": "bigan",
            "resettable": True,
            "intrinsic_norm": "rnd",
            "num_envs": 8,
            "lr": 1e-3,
        },
    }
    for (method, seed), cfg in configs.items():
        run = mod.run_dir(tmp_path, "multiroom", method, seed)
        (run / "csv" / "scalars" / "time").mkdir(parents=True)
        (run / "csv" / "scalars" / "time" / "sps.csv").write_text("1024,100.0\n")
        (run / "config.json").write_text(json.dumps(cfg))
    res = mod.aggregate(tmp_path, "multiroom")
    assert res["ppo"]["settings"] == {
        "env": "multiroom",
        "num_envs": 16,
        "rollout_steps": 128,
        "lr": 2.5e-4,
        "max_episode_steps": None,
        "code_version": "<unrecorded>",  # these runs have no run_info.json
    }
    assert res["random"]["settings"] == res["ppo"]["settings"]
    assert res["ppo_rnd"]["settings"] == res["ppo"]["settings"]  # intrinsic_norm makes an arm (adventurer_eq5)
    assert res["adventurer_reset"]["settings"]["lr"] == {"per_seed": [2.5e-4, 1e-3]}
    assert mod.mismatched_settings(res) == {
        "num_envs": {"random": 16, "ppo": 16, "ppo_rnd": 16, "adventurer_reset": 8},
        "lr": {"random": 2.5e-4, "ppo": 2.5e-4, "ppo_rnd": 2.5e-4, "adventurer_reset": {"per_seed": [2.5e-4, 1e-3]}},
    }
    # a key one run's config lacks (it ran before the key existed) is not read as shared; nor is the code version
    ppo0 = mod.run_dir(tmp_path, "multiroom", "ppo", 0)
    (ppo0 / "config.json").write_text(json.dumps({**configs[("ppo", 0)], "vector_env": True}))
    (ppo0 / "run_info.json").write_text(json.dumps({"starts": [{"git_commit": "abc", "resumed": False}]}))
    again = mod.aggregate(tmp_path, "multiroom")["ppo"]["settings"]
    assert again["vector_env"] == {"per_seed": [True, mod.ABSENT]}
    # ... unless it came with the earlier runs' behaviour as its value: minigrid_obs, policy_obs_norm
    (ppo0 / "config.json").write_text(json.dumps({**configs[("ppo", 0)], "minigrid_obs": "pixels"}))
    assert mod.aggregate(tmp_path, "multiroom")["ppo"]["settings"]["minigrid_obs"] == "pixels"
    (ppo0 / "config.json").write_text(json.dumps({**configs[("ppo", 0)], "minigrid_obs": "symbolic"}))
    assert mod.aggregate(tmp_path, "multiroom")["ppo"]["settings"]["minigrid_obs"] == {
        "per_seed": ["symbolic", "pixels"]
    }
    (ppo0 / "config.json").write_text(json.dumps({**configs[("ppo", 0)], "policy_scale": "state"}))
    assert mod.aggregate(tmp_path, "multiroom")["ppo"]["settings"]["policy_scale"] == "state"
    (ppo0 / "config.json").write_text(json.dumps({**configs[("ppo", 0)], "vector_env": True}))
    assert again["code_version"] == {"per_seed": ["abc", "<unrecorded>"]}
    last = mod.markdown_table(res, "multiroom").splitlines()[-1]
    assert (
        last.startswith("Settings that differ between the methods: ")
        and "adventurer_reset 8" in last
        and "lr (" in last
    )
    del res["adventurer_reset"]
    assert mod.mismatched_settings(res) == {} and "Settings that differ" not in mod.markdown_table(res, "multiroom")


def test_memory_says_where_a_montezuma_runs_memory_stood(tmp_path):
    from torchrl_adventurer.checkpoint import load_checkpoint
    from torchrl_adventurer.trainers.adventurer import main

    mod = _exploration()
    run = tmp_path / "reset"
    args = ["env=montezuma", "resettable=true", "memory_size=4", "rollout_steps=16", "num_envs=2", "total_frames=64"]
    small = 'novelty_kwargs={"latent_dim": 8, "hidden": 32, "channels": [8, 8, 8]}'
    main([*args, small, "obs_norm_warmup=16", "progress=false", "pictures=false", f"output_dir={run}"])
    kept = load_checkpoint(run / "checkpoint.pt")["parts"]["memory"]["previous"]
    where = mod.memory_rooms(run)
    # 64 steps from the start stay in room 1, without the key: every kept state restored and read there
    assert where == {"states": len(kept), "rooms": {1: len(kept)}, "with_key": 0} and len(kept) == 4
    config = json.loads((run / "config.json").read_text())
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "config.json").write_text(json.dumps({**config, "resettable": False}))
    with pytest.raises(ValueError, match="is not a resettable Montezuma run"):
        mod.memory_rooms(tmp_path / "plain")


def test_a_robotics_run_is_evaluated_with_the_policy_it_trained(tmp_path):
    """``evaluate`` builds the policy from the run's config: a robotics run normalises its observations
    (``policy_obs_norm``, the task's default) and may hold a state-independent scale (``policy_scale``), and
    its checkpoint's weights load only into that policy."""
    mod = _exploration()
    run = ["run", "--quick", "--env", "fetch_pick_and_place", "--seeds", "0", "--methods", "ppo", "--root"]
    quick = ["policy_scale=parameter", "pictures=false", "ppo_epochs=1", "num_minibatches=2", "total_frames=512"]
    assert mod.main([*run, str(tmp_path), "--export", "", *quick]) == {"ppo/seed0": "ran"}
    cfg = json.loads((mod.run_dir(tmp_path, "fetch_pick_and_place", "ppo", 0) / "config.json").read_text())
    assert cfg["policy_obs_norm"] is True and cfg["policy_scale"] == "parameter"
    result = mod.evaluate_from_start(
        mod.run_dir(tmp_path, "fetch_pick_and_place", "ppo", 0), episodes_per_env=1, num_envs=2
    )
    assert result["episodes"] == 2 and 0.0 <= result["eval/start_success"] <= 1.0
