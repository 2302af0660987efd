"""benchmarks/cleanrl_compare.py's bookkeeping: the rounds are interleaved, each row is
its rounds' median, each ratio the median of its rounds' ratios, and a window whose
ratios moved between rounds is marked unreadable (one that slowed down evenly is not).
(The runs themselves need a CleanRL checkout and its own venv: the benchmark, not the suite.)"""

import argparse
import json

import pytest
from conftest import load_script


def _compare():
    return load_script("benchmarks/cleanrl_compare.py")


def _scripted(mod, monkeypatch, rates):
    """Replace both runners: each call logs its configuration and returns its next scripted rate."""
    calls = []

    def cleanrl(python, script, iterations):
        name = {"ppo_atari_envpool.py": "cleanrl_ppo", "ppo_rnd_envpool.py": "cleanrl_ppo_rnd"}[script.name]
        calls.append(name)
        return {"sps": rates[name].pop(0), "printed_sps_last": 0, "iterations": iterations}

    def ours(novelty, iterations, keys=()):
        arm = {"none": "ppo", "rnd": "ppo_rnd", "bigan": "ppo_adventurer"}[novelty]
        name = f"ours_{arm}" + ("_bf16" if keys else "")
        calls.append(name)
        return {"sps": rates[name].pop(0), "iterations": iterations}

    monkeypatch.setattr(mod, "cleanrl_sps", cleanrl)
    monkeypatch.setattr(mod, "ours_sps", ours)
    return calls


ARGS = ["--cleanrl-dir", "/nowhere", "--cleanrl-python", "python", "--iterations", "4"]


def test_rounds_are_interleaved_and_rows_are_their_medians(monkeypatch, tmp_path):
    mod = _compare()
    rates = {
        "cleanrl_ppo": [240.0, 250.0],
        "ours_ppo": [300.0, 310.0],
        "cleanrl_ppo_rnd": [100.0, 104.0],
        "ours_ppo_rnd": [200.0, 206.0],
        "ours_ppo_adventurer": [180.0, 190.0],
    }
    calls = _scripted(mod, monkeypatch, rates)
    res = mod.main([*ARGS, "--json", str(tmp_path / "w.json")])
    order = ["cleanrl_ppo", "ours_ppo", "cleanrl_ppo_rnd", "ours_ppo_rnd", "ours_ppo_adventurer"]
    assert calls == order + order  # every configuration once per round, in the same order
    assert res["cleanrl_ppo"]["rounds"] == [240.0, 250.0] and res["cleanrl_ppo"]["sps"] == 245.0
    assert res["ours_ppo_adventurer"]["spread"] == pytest.approx(10 / 180)
    assert res["settings"]["readable"] and res["settings"]["unsteady"] == res["settings"]["speed_moved"] == []
    assert res["ratio_rounds"]["ours_ppo / cleanrl_ppo"] == [300 / 240, 310 / 250]
    assert res["ratios"]["ours_ppo / cleanrl_ppo"] == pytest.approx((300 / 240 + 310 / 250) / 2)
    assert res["ratios"]["ours_ppo_adventurer / cleanrl_ppo_rnd"] == pytest.approx((180 / 100 + 190 / 104) / 2)
    assert res["ratios"]["ours_ppo_adventurer / ours_ppo_rnd"] == pytest.approx((180 / 200 + 190 / 206) / 2)
    assert json.loads((tmp_path / "w.json").read_text()) == res


def test_a_window_whose_speed_moved_is_not_readable(monkeypatch, capsys):
    mod = _compare()
    rates = {
        "cleanrl_ppo": [240.0, 241.0],
        "ours_ppo": [230.0, 232.0],
        "cleanrl_ppo_rnd": [145.0, 52.0],  # the machine slowed down in round 2
        "ours_ppo_rnd": [190.0, 195.0],
        "ours_ppo_adventurer": [166.0, 168.0],
        "ours_ppo_bf16": [300.0, 301.0],
        "ours_ppo_rnd_bf16": [260.0, 200.0],
        "ours_ppo_adventurer_bf16": [250.0, 251.0],
    }
    _scripted(mod, monkeypatch, rates)
    res = mod.main([*ARGS, "--variant", "bf16=compute_dtype=bfloat16"])
    assert not res["settings"]["readable"]
    assert res["settings"]["speed_moved"] == ["cleanrl_ppo_rnd", "ours_ppo_rnd_bf16"]
    assert res["settings"]["unsteady"] == [  # every ratio with a row that moved alone; not the others
        "ours_ppo_rnd / cleanrl_ppo_rnd",
        "ours_ppo_adventurer / cleanrl_ppo_rnd",
        "ours_ppo_rnd_bf16 / cleanrl_ppo_rnd",
        "ours_ppo_adventurer_bf16 / cleanrl_ppo_rnd",
        "ours_ppo_adventurer_bf16 / ours_ppo_rnd_bf16",
    ]
    assert "do not read them" in capsys.readouterr().err


def test_a_window_that_slowed_down_evenly_keeps_its_ratios(monkeypatch, capsys):
    mod = _compare()
    first = {"cleanrl_ppo": 250.0, "ours_ppo": 240.0, "cleanrl_ppo_rnd": 128.0, "ours_ppo_rnd": 200.0}
    first["ours_ppo_adventurer"] = 130.0
    _scripted(mod, monkeypatch, {k: [v, 0.76 * v] for k, v in first.items()})  # round 2 on a slower machine
    res = mod.main(ARGS)
    assert res["settings"]["speed_moved"] == list(first)  # every row moved by 24 % ...
    assert res["settings"]["readable"] and res["settings"]["unsteady"] == []  # ... and no ratio did
    assert res["ratios"]["ours_ppo_adventurer / cleanrl_ppo_rnd"] == pytest.approx(130 / 128)
    assert "warning" not in capsys.readouterr().err


def test_one_round_cannot_be_read_and_bad_arguments_are_named(monkeypatch, capsys):
    mod = _compare()
    rates = {k: [100.0] for k in ("cleanrl_ppo", "ours_ppo", "cleanrl_ppo_rnd", "ours_ppo_rnd", "ours_ppo_adventurer")}
    _scripted(mod, monkeypatch, rates)
    assert not mod.main([*ARGS, "--rounds", "1"])["settings"]["readable"]  # nothing to tell a change of speed by
    with pytest.raises(SystemExit):
        mod.main([*ARGS, "--rounds", "0"])
    assert "--rounds must be at least 1" in capsys.readouterr().err
    with pytest.raises(argparse.ArgumentTypeError, match="write LABEL=KEY=VALUE"):
        mod.parse_variant("bf16")
