"""Issue 6: the validation harness and both scripts' --quick runs."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import load_script

from torchrl_adventurer.validation import histogram_kl, synthetic_images


def _script(name):
    return load_script(f"recipes/{name}.py")


@pytest.fixture
def saved_figures(monkeypatch):
    """The figures ``savefig`` was called on (they keep their axes after ``plt.close``)."""
    import matplotlib.figure

    saved, original = [], matplotlib.figure.Figure.savefig

    def record(self, fname, *args, **kwargs):
        saved.append((self, Path(fname)))
        return original(self, fname, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    return saved


def _kl_by_hand(p_scores, q_scores, lo, hi, bins=50, smoothing=1e-3):
    """The protocol's KL from its definition: min-max scale with the setting's
    range, 50 equal bins on [0, 1], + 1e-3 per bin, renormalised, nats."""

    def hist(v):
        x = np.clip((np.asarray(v, np.float64) - lo) / (hi - lo), 0.0, 1.0)
        h = np.bincount(np.minimum(np.floor(x * bins).astype(int), bins - 1), minlength=bins) / len(x) + smoothing
        return h / h.sum()

    p, q = hist(p_scores), hist(q_scores)
    return float(np.sum(p * np.log(p / q)))


def test_histogram_kl_matches_a_hand_computation():
    p = torch.tensor([0.05, 0.15, 0.15, 0.85])  # bins of [0, 0.5), [0.5, 1]: 3 / 1
    q = torch.tensor([0.1, 0.6, 0.7, 0.9])  # 1 / 3
    pp = [0.75 + 0.01, 0.25 + 0.01]
    qq = [0.25 + 0.01, 0.75 + 0.01]
    pp, qq = [v / sum(pp) for v in pp], [v / sum(qq) for v in qq]
    expected = sum(a * math.log(a / b) for a, b in zip(pp, qq))
    assert abs(histogram_kl(p, q, lo=0.0, hi=1.0, bins=2, smoothing=0.01) - expected) < 1e-12
    assert histogram_kl(p, p, lo=0.0, hi=1.0) == 0.0


def test_synthetic_dataset_is_deterministic_and_balanced():
    x, y = synthetic_images(5, seed=3)
    x2, _ = synthetic_images(5, seed=3)
    assert x.shape == (50, 3, 32, 32) and x.dtype == torch.uint8 and torch.equal(x, x2)
    assert torch.bincount(y).tolist() == [5] * 10


def test_novelty_montezuma_quick(tmp_path, monkeypatch, saved_figures):
    script = _script("novelty_montezuma")
    protocol, runs = script.two_room_protocol, []  # keep each estimator's scores and KL terms
    monkeypatch.setattr(script, "two_room_protocol", lambda *a, **k: runs.append(protocol(*a, **k)) or runs[-1])
    res = script.main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert (
        saved["estimators"] == res["estimators"]
        and list(res["estimators"]) == list(script.ESTIMATORS)
        and len(runs) == 8
    )
    for (label, e), run in zip(res["estimators"].items(), runs):
        s1, s2 = run["setting1"], run["setting2"]
        # each metric, recomputed from the scores the estimators gave
        kl1 = {
            t: _kl_by_hand(s1["scores"][p], s1["scores"][q], *s1["range"])
            for t, p, q in (("kl_d1b_d1a", "d1b", "d1a"), ("kl_d2b_d1a", "d2b", "d1a"))
        }
        kl2 = {
            t: _kl_by_hand(s2["scores"][p], s2["scores"][q], *s2["range"])
            for t, p, q in (("kl_d1b_d1a", "d1b", "d1a"), ("kl_d2b_d2a", "d2b", "d2a"))
        }
        assert e["setting1"]["per_seed"] == [pytest.approx(kl1["kl_d1b_d1a"] - kl1["kl_d2b_d1a"], abs=1e-9)], label
        assert e["setting2"]["per_seed"] == [pytest.approx(kl2["kl_d1b_d1a"] + kl2["kl_d2b_d2a"], abs=1e-9)], label
        assert (
            e["setting2"]["mean"] == e["setting2"]["per_seed"][0] and e["setting2"]["std"] == 0.0
        )  # --quick: one seed
        # what the protocol predicts, with margins (measured at this budget with 6 estimator seeds over
        # 2 room-frame draws, 48 runs: setting 1 <= -1.88; the setting-2 KL of room 2 at most 0.19 of
        # its setting-1 KL; room 2's novelty gap to D1a at least 0.119 of the range smaller in setting 2):
        # trained on room 1 only, held-out room-1 states look familiar and room-2 states do not ...
        assert e["setting1"]["mean"] < -1.0, label
        # ... and once room 2 is trained on too, its held-out states look like its training half ...
        assert s2["kl_d2b_d2a"] < 0.5 * s1["kl_d2b_d1a"], label
        # ... and less novel, next to room 1's training states, than when only room 1 was trained on
        gap = {
            k: (np.mean(r["scores"]["d2b"]) - np.mean(r["scores"]["d1a"])) / (r["range"][1] - r["range"][0])
            for k, r in run.items()
        }
        assert gap["setting2"] < gap["setting1"] - 0.05, (label, gap)
    assert (tmp_path / "results.md").read_text().count("\n") == 10
    pngs = sorted(tmp_path.glob("hist_*.png"))
    assert len(pngs) == 8 and sorted(p for _, p in saved_figures) == pngs
    for (fig, _), (label, e) in zip(saved_figures, res["estimators"].items()):
        titles = [ax.get_title() for ax in fig.axes]
        assert titles == [f"{label}: {s} (metric {e[s]['mean']:.3f})" for s in ("setting1", "setting2")]
        assert [[t.get_text() for t in ax.get_legend().get_texts()] for ax in fig.axes] == [
            ["D1A", "D1B", "D2B"],
            ["D1A", "D1B", "D2A", "D2B"],
        ]


def test_novelty_cifar10_quick(tmp_path, saved_figures):
    res = _script("novelty_cifar10").main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["data"] == "synthetic" and set(saved["mean_novelty"]) == {"1", "2"}
    assert set(saved["mean_novelty"]["1"]) == {"0", "100"}
    # the plot: one line per label, mean novelty against n, and the reference
    png = tmp_path / "novelty_vs_n.png"
    assert png.is_file() and [p for _, p in saved_figures] == [png]
    (ax,) = saved_figures[0][0].axes
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert sorted(lines) == ["label 0 (reference)", "label 1", "label 2"]
    assert sorted(t.get_text() for t in ax.get_legend().get_texts()) == sorted(lines)
    for i in ("1", "2"):
        assert list(lines[f"label {i}"].get_xdata()) == [0, 100]
        assert list(lines[f"label {i}"].get_ydata()) == pytest.approx(
            [saved["mean_novelty"][i]["0"], saved["mean_novelty"][i]["100"]]
        )
    assert list(lines["label 0 (reference)"].get_ydata()) == pytest.approx([saved["reference"]] * 2)
    # trained on label i too, its test images get less novel
    assert all(c["100"] < c["0"] for c in res["mean_novelty"].values())


def test_load_cifar10_reads_the_python_batches(tmp_path):
    import pickle

    import numpy as np
    import pytest

    from torchrl_adventurer.validation import load_cifar10

    root = tmp_path / "cifar-10-batches-py"
    root.mkdir()
    rng = np.random.default_rng(0)
    for name in [f"data_batch_{i}" for i in range(1, 6)] + ["test_batch"]:
        batch = {b"data": rng.integers(0, 256, (4, 3072), dtype=np.uint8), b"labels": [0, 1, 2, 3]}
        (root / name).write_bytes(pickle.dumps(batch))
    train_x, train_y, test_x, test_y = load_cifar10(str(tmp_path))
    assert train_x.shape == (20, 3, 32, 32) and test_x.shape == (4, 3, 32, 32) and train_y.tolist()[:4] == [0, 1, 2, 3]
    (root / "test_batch").unlink()
    with pytest.raises(FileNotFoundError, match="test_batch"):
        load_cifar10(str(tmp_path))
