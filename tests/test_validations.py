"""Issue 6: the validation harness and both scripts' --quick runs."""

import importlib.util
import json
import math
from pathlib import Path

import torch

from torchrl_adventurer.validation import histogram_kl, synthetic_images

ROOT = Path(__file__).resolve().parents[1]


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "recipes" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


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


def test_novelty_montezuma_quick(tmp_path):
    res = _script("novelty_montezuma").main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["estimators"]) == set(res["estimators"]) and len(saved["estimators"]) == 8
    for e in saved["estimators"].values():
        assert math.isfinite(e["setting1"]["mean"]) and math.isfinite(e["setting2"]["mean"])
        assert e["setting2"]["mean"] >= 0  # a sum of KLs
    assert (tmp_path / "results.md").read_text().count("\n") == 10
    assert len(list(tmp_path.glob("hist_*.png"))) == 8


def test_novelty_cifar10_quick(tmp_path):
    res = _script("novelty_cifar10").main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["data"] == "synthetic" and set(saved["mean_novelty"]) == {"1", "2"}
    assert set(saved["mean_novelty"]["1"]) == {"0", "100"}
    assert (tmp_path / "novelty_vs_n.png").stat().st_size > 5_000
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
