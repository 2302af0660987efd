"""Reading run folders: curves up to a budget, labels, and the exploration aggregate."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import load_script

from torchrl_adventurer.checkpoint import save_checkpoint
from torchrl_adventurer.plotting import _label, plot_runs, read_scalar, window_means


def _csv(run: Path, metric: str, frames, values) -> None:
    f = run / "csv" / "scalars" / f"{metric}.csv"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text("".join(f"{n},{v}\n" for n, v in zip(frames, values)))


def _fake_run(path: Path, frames: list[int], cells: list[float], **config) -> Path:
    for metric, values in {
        "time/sps": [300.0] * len(frames),
        "train/binned_cells": cells,
        "train/rooms_visited": [1.0] * len(frames),
    }.items():
        _csv(path, metric, frames, values)
    (path / "config.json").write_text(json.dumps({"env": "montezuma", **config}))
    return path


def _exploration():
    return load_script("benchmarks/exploration.py")


@pytest.fixture
def saved_figures(monkeypatch):
    """The figures ``savefig`` was called on (they keep their axes after ``plt.close``)."""
    import matplotlib.figure

    saved = []
    original = matplotlib.figure.Figure.savefig

    def record(self, fname, *args, **kwargs):
        saved.append((self, Path(fname)))
        return original(self, fname, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    return saved


def _panels(fig) -> dict:
    """title -> {legend label: (x, y)} of the figure's visible axes."""
    out = {}
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        lines = {
            line.get_label(): (np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float))
            for line in ax.get_lines()
        }
        legend = ax.get_legend()
        if lines:
            assert sorted(t.get_text() for t in legend.get_texts()) == sorted(lines)
        else:
            assert legend is None
        out[ax.get_title()] = lines
    return out


def test_points_fall_in_the_window_their_step_ends_in():
    points = [(1, 0.0), (10, 1.0), (11, 1.0), (20, 0.0), (25, 1.0)]
    assert window_means(points, 10, 30) == [0.5, 0.5, 1.0]
    assert window_means([(5, 1.0)], 10, 30) == [1.0, None, None]  # an empty window is None, not 0
    # a remainder of under half a window joins the last window instead of making one of its own
    assert window_means([(5, 1.0), (20, 0.0), (21, 1.0)], 10, 21) == [1.0, 0.5]
    assert window_means([(5, 1.0), (20, 0.0), (26, 1.0)], 10, 26) == [1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="positive window"):
        window_means(points, 0, 30)


def test_read_scalar_stops_at_max_frames(tmp_path):
    run = _fake_run(tmp_path, [1024, 2048, 3072], [10.0, 20.0, 30.0])
    assert read_scalar(run, "train/binned_cells").tolist() == [[1024, 10], [2048, 20], [3072, 30]]
    assert read_scalar(run, "train/binned_cells", max_frames=2048).tolist() == [[1024, 10], [2048, 20]]
    assert read_scalar(run, "never/logged").shape == (0, 2)


def test_resettable_runs_get_their_own_curve(tmp_path, saved_figures):
    frames = [1024, 2048, 3072, 4096]
    a = _fake_run(tmp_path / "a", frames, [1.0, 4.0, 9.0, 16.0], novelty="bigan", resettable=False)
    b = _fake_run(tmp_path / "b", frames, [2.0, 3.0, 7.0, 5.0], novelty="bigan", resettable=True)
    assert _label(a) == "montezuma / ppo + bigan" and _label(b) == "montezuma / ppo + bigan / resettable"
    half = _fake_run(tmp_path / "half", frames, [0.0] * 4, novelty="bigan", resettable=True, memory_probability=0.5)
    assert _label(half) == "montezuma / ppo + bigan / resettable, 0.5 of resets"  # not one curve with every reset's arm
    for rule, named in (("new_states", "new states"), (None, "new states"), ("goal_learned", "goal learned")):
        cfg = {"memory_share_rule": rule} if rule else {}  # a config from before the rule was recorded: new_states
        auto = _fake_run(
            tmp_path / f"auto_{rule}",
            frames,
            [0.0] * 4,
            novelty="bigan",
            resettable=True,
            memory_probability="auto",
            **cfg,
        )
        assert _label(auto) == f"montezuma / ppo + bigan / resettable, adaptive share of resets ({named})"
    png = plot_runs([a, b], tmp_path / "c.png", metrics=("train/binned_cells", "train/rooms_visited"), points=4)
    assert png.is_file() and [p for _, p in saved_figures] == [png]
    panels = _panels(saved_figures[0][0])
    assert list(panels) == ["train/binned_cells", "train/rooms_visited"]
    cells = panels["train/binned_cells"]
    assert sorted(cells) == ["montezuma / ppo + bigan (n=1)", "montezuma / ppo + bigan / resettable (n=1)"]
    # 4 grid points over [1024, 4096]: the logged frames, so the curves are the CSV values
    for label, values in (
        ("montezuma / ppo + bigan (n=1)", [1, 4, 9, 16]),
        ("montezuma / ppo + bigan / resettable (n=1)", [2, 3, 7, 5]),
    ):
        x, y = cells[label]
        assert x.tolist() == frames and y.tolist() == values, label
    assert all(y.tolist() == [1.0] * 4 for _, y in panels["train/rooms_visited"].values())

    # up to a budget: only the rows logged by then, on a grid between them (linear interpolation)
    plot_runs([a, b], tmp_path / "d.png", metrics=("train/binned_cells",), max_frames=3072, points=5)
    x, y = _panels(saved_figures[1][0])["train/binned_cells"]["montezuma / ppo + bigan (n=1)"]
    assert x.tolist() == [1024, 1536, 2048, 2560, 3072] and y.tolist() == [1.0, 2.5, 4.0, 6.5, 9.0]


def test_seeds_of_an_arm_share_one_curve_their_mean(tmp_path, saved_figures):
    frames = [1000, 2000, 3000]
    seeds = [[0.0, 2.0, 4.0], [2.0, 6.0, 4.0], [4.0, 4.0, 10.0]]
    runs = [_fake_run(tmp_path / f"ppo{i}", frames, v, novelty="none") for i, v in enumerate(seeds)]
    runs.append(_fake_run(tmp_path / "rnd", frames, [5.0, 5.0, 5.0], novelty="rnd"))
    _csv(runs[-1], "novelty/mean", frames, [0.5, 0.25, 0.125])  # only the arm with an estimator logs novelty
    metrics = ("train/binned_cells", "train/rooms_visited", "train/key_pickups", "novelty/mean")
    plot_runs(runs, tmp_path / "c.png", metrics=metrics, points=3, columns=3)
    fig = saved_figures[0][0]
    assert len(fig.axes) == 6 and sum(ax.get_visible() for ax in fig.axes) == 4  # 2 rows of 3, the last 2 hidden
    panels = _panels(fig)
    assert list(panels) == list(metrics)
    assert panels["train/key_pickups"] == {}  # never logged: no curve, no legend
    x, y = panels["train/binned_cells"]["montezuma / ppo (n=3)"]
    assert x.tolist() == frames and y.tolist() == pytest.approx([2.0, 4.0, 6.0])
    assert panels["train/binned_cells"]["montezuma / ppo + rnd (n=1)"][1].tolist() == [5.0] * 3
    assert list(panels["novelty/mean"]) == ["montezuma / ppo + rnd (n=1)"] and panels["novelty/mean"][
        "montezuma / ppo + rnd (n=1)"
    ][1].tolist() == [0.5, 0.25, 0.125]
    # the band is mean -+ std over the seeds (population std)
    ax = fig.axes[0]
    band = ax.collections[0].get_paths()[0].vertices[:, 1]
    std = np.std(np.array(seeds), axis=0)
    assert band.min() == pytest.approx((np.array([2.0, 4.0, 6.0]) - std).min()) and band.max() == pytest.approx(
        (np.array([2.0, 4.0, 6.0]) + std).max()
    )
    # one colour per arm in every panel, also where another arm has no curve
    colours = [(line.get_label().split(" (n=")[0], line.get_color()) for a in fig.axes for line in a.get_lines()]
    assert len(colours) == 2 * 2 + 1 and len(set(colours)) == 2 and len(dict(colours)) == 2


def test_the_band_stays_within_what_the_seeds_logged(tmp_path, saved_figures):
    # a rate where two seeds sit at 1.0 and one below: mean + std is above 1, which no seed logged
    frames = [1000, 2000]
    seeds = [[0.0, 1.0], [1.0, 1.0], [1.0, 0.5]]
    runs = [_fake_run(tmp_path / f"ppo{i}", frames, v, novelty="none") for i, v in enumerate(seeds)]
    plot_runs(runs, tmp_path / "c.png", metrics=("train/binned_cells",), points=2)
    ax = saved_figures[0][0].axes[0]
    band = ax.collections[0].get_paths()[0].vertices[:, 1]
    ys = np.array(seeds)
    assert (ys.mean(0) + ys.std(0)).max() > 1.0  # the unclipped band would leave [0, 1]
    assert band.max() == pytest.approx(1.0) and band.min() == pytest.approx((ys.mean(0) - ys.std(0)).min())


def test_more_than_ten_arms_still_get_a_colour_each(tmp_path, saved_figures):
    """matplotlib's colour cycle has 10 colours: the 11th arm of a grid would take the first arm's."""
    frames = [1000, 2000]
    runs = [_fake_run(tmp_path / f"arm{i}", frames, [1.0, 2.0], env=f"task{i:02d}") for i in range(12)]
    plot_runs(runs, tmp_path / "many.png", metrics=("train/binned_cells",), points=2)
    lines = saved_figures[0][0].axes[0].get_lines()
    from matplotlib.colors import to_rgba

    assert len(lines) == 12 and len({to_rgba(line.get_color()) for line in lines}) == 12  # "C10" is "C0"
    # one legend under the panels, each arm once with its colour, and none in a panel (it would fill it)
    fig = saved_figures[0][0]
    assert fig.axes[0].get_legend() is None and len(fig.legends) == 1
    entries = {
        t.get_text(): to_rgba(h.get_color()) for t, h in zip(fig.legends[0].get_texts(), fig.legends[0].legend_handles)
    }
    assert entries == {line.get_label(): to_rgba(line.get_color()) for line in lines}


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


def test_aggregate_is_the_iqm_of_each_run_s_final_value(tmp_path):
    # skewed seeds, so the IQM is neither the mean nor the median; episode
    # returns are averaged over a run's last 10 rows, cumulative counts are
    # read at the last row
    mod = _exploration()
    frames = [1024 * i for i in range(1, 13)]  # 12 rows
    cells_final = [0.0, 1.0, 2.0, 6.0, 100.0]
    returns = {}
    for seed, c in enumerate(cells_final):
        run = _fake_run(
            mod.run_dir(tmp_path, "montezuma", "ppo", seed), frames, [c * i / 12 for i in range(1, 13)], novelty="none"
        )
        ret = [50.0, 50.0] + [float(seed * 10 + i) for i in range(10)]  # 2 early rows left out, then seed*10 + 0..9
        ret[-1] += 100.0 * (seed == 4)  # a skewed last row for one seed
        _csv(run, "train/episode_return", frames, ret)
        returns[seed] = ret
    res = mod.aggregate(tmp_path, "montezuma")["ppo"]

    cells = res["train/binned_cells"]
    assert cells["per_seed"] == cells_final
    # IQM by hand: 5 sorted values, drop floor(5 / 4) = 1 at each end, average the middle 3
    assert cells["iqm"] == pytest.approx((1.0 + 2.0 + 6.0) / 3)
    assert cells["iqm"] != pytest.approx(sum(cells_final) / 5) and cells["iqm"] != pytest.approx(
        2.0
    )  # mean 21.8, median 2
    assert cells["ci_low"] <= cells["iqm"] <= cells["ci_high"] and cells["ci_low"] < cells["ci_high"]
    assert 0.0 <= cells["ci_low"] and cells["ci_high"] <= 100.0

    ep = res["train/episode_return"]
    last10 = [sum(returns[s][-10:]) / 10 for s in range(5)]  # 4.5, 14.5, 24.5, 34.5, 44.5 + 10
    assert last10 == [4.5, 14.5, 24.5, 34.5, 54.5]
    assert ep["per_seed"] == pytest.approx(last10)
    assert [returns[s][-1] for s in range(5)] != pytest.approx(last10)  # not the last row alone ...
    assert [sum(r) / 12 for r in returns.values()] != pytest.approx(last10)  # ... nor every row
    assert ep["iqm"] == pytest.approx((14.5 + 24.5 + 34.5) / 3) and ep["ci_low"] <= ep["iqm"] <= ep["ci_high"]

    # at a budget: the last 10 rows logged by then (rows 1..10 at 10240 frames)
    at = mod.aggregate(tmp_path, "montezuma", at=10240)["ppo"]
    assert at["train/episode_return"]["per_seed"] == pytest.approx([sum(returns[s][:10]) / 10 for s in range(5)])
    assert at["train/binned_cells"]["per_seed"] == pytest.approx([c * 10 / 12 for c in cells_final])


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
    (run / "csv" / "scalars" / "train" / "frames_from_memory.csv").write_text("1024,0.0\n2048,0.75\n")
    (run / "csv" / "scalars" / "train" / "episodes.csv").write_text("2048,3.0\n")
    save_checkpoint({"frames": 2048, "weights": torch.zeros(1000)}, run / "checkpoint.pt")
    export = tmp_path / "export"
    dest = mod.export_run(run, mod.run_dir(export, "montezuma", "ppo", 0), "montezuma")
    kept = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert kept == [
        "config.json",
        "csv/scalars/time/sps.csv",
        "csv/scalars/train/binned_cells.csv",
        "csv/scalars/train/episodes.csv",  # kept: the episodes' mean length
        "csv/scalars/train/frames_from_memory.csv",  # kept: what a resettable arm's share did
        "csv/scalars/train/rooms_visited.csv",
    ]
    assert mod.aggregate(export, "montezuma")["ppo"]["train/binned_cells"]["per_seed"] == [4.0]

    ran = []
    monkeypatch.setattr(mod.subprocess, "run", lambda *a, **k: ran.append(a))
    assert mod.run_one(tmp_path / "runs", "montezuma", "ppo", 0, 2048, [], export=export) == "exported"
    assert mod.run_one(tmp_path / "runs", "montezuma", "ppo", 0, 4096, [], export=export) == "ran" and len(ran) == 1


def test_a_lone_spike_is_clipped_and_said_so_a_high_curve_is_not(tmp_path, saved_figures):
    """One arm's spike of a point would flatten every curve of its panel: the y-range leaves it out and the
    title says so. A curve that rises far above the others over many points, or the same rare values in two
    arms, keep the full range."""
    frames = list(range(1000, 51000, 1000))
    flat = [0.1 * (i % 5) for i in range(50)]
    spike = [*flat[:30], 1e5, *flat[31:]]
    high = [float(100 * i) for i in range(50)]
    runs = [
        _fake_run(tmp_path / "a", frames, flat, novelty="none"),
        _fake_run(tmp_path / "b", frames, spike, novelty="rnd"),
        _fake_run(tmp_path / "c", frames, high, novelty="bigan"),
    ]
    plot_runs(runs[:2], tmp_path / "spike.png", metrics=("train/binned_cells",), points=50)
    plot_runs([runs[0], runs[2]], tmp_path / "high.png", metrics=("train/binned_cells",), points=50)
    clipped, kept = saved_figures[0][0].axes[0], saved_figures[1][0].axes[0]
    assert clipped.get_title() == "train/binned_cells (y clipped: one arm's spike)"
    lo, hi = clipped.get_ylim()
    assert lo < 0.0 and 0.4 <= hi < 1.0  # the flat curves' 0-0.4 range, not the spike's 1e5
    assert kept.get_title() == "train/binned_cells" and kept.get_ylim()[1] >= 4900.0
    # a sparse reward's rare returns in two arms are values, not one arm's spike: the full range stays
    plot_runs(
        [runs[1], _fake_run(tmp_path / "d", frames, spike, novelty="vae")],
        tmp_path / "two.png",
        metrics=("train/binned_cells",),
        points=50,
    )
    both = saved_figures[2][0].axes[0]
    assert both.get_title() == "train/binned_cells" and both.get_ylim()[1] >= 1e5
