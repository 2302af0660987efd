"""The statistics the package and its benchmarks compute: ``torchrl_adventurer.stats.fold_moments``
(the normalisers' running moments, with and without a window) against numpy, and the IQM over
seeds that ``benchmarks/exploration.py aggregate`` reports (through TorchRL's ``bootstrap_estimate``,
checked once here on its own)."""

import json

import numpy as np
import pytest
import torch
from conftest import load_script
from torchrl.collectors import bootstrap_estimate

from torchrl_adventurer.stats import fold_moments

SKEWED = [100.0, 0.0, 6.0, 2.0, 1.0]  # sorted: 0, 1, 2, 6, 100; mean 21.8, median 2


def _iqm_by_hand(values: list[float]) -> float:
    """Mean of what is left after dropping floor(n / 4) samples at each end."""
    v = sorted(values)
    k = len(v) // 4
    kept = v[k : len(v) - k]
    return sum(kept) / len(kept)


def _buffers(shape=(), dtype=torch.float64, mean=0.0, var=1.0):
    return (
        torch.full(shape, mean, dtype=dtype),
        torch.full(shape, var, dtype=dtype),
        torch.zeros((), dtype=torch.float64),
    )


def _fold_all(batches, decay=None, shape=(), dtype=torch.float64):
    mean, var, count = _buffers(shape, dtype)
    weights = []
    for b in batches:
        t = torch.as_tensor(b, dtype=dtype)
        weights.append(float(fold_moments(mean, var, count, t.mean(0), t.var(0, unbiased=False), len(b), decay=decay)))
    return mean, var, count, weights


def _batches(seed: int, sizes=(5, 1, 12, 7, 30), features: int = 3) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(loc=i, scale=i + 1, size=(n, features)) for i, n in enumerate(sizes)]


def test_bootstrap_iqm_as_aggregate_calls_it_is_the_trimmed_mean_within_the_data():
    """The one check of TorchRL's function itself, called as ``aggregate`` calls it."""
    est = bootstrap_estimate(
        torch.tensor(SKEWED, dtype=torch.float64), statistic="iqm", generator=torch.Generator().manual_seed(0)
    )
    assert float(est["estimate"]) == pytest.approx(_iqm_by_hand(SKEWED)) == pytest.approx(3.0)  # not 21.8, not 2
    assert 0.0 <= float(est["ci_low"]) < float(est["estimate"]) < float(est["ci_high"]) <= 100.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fold_moments_over_several_batches_equals_numpys_moments_of_all_of_them(seed):
    batches = _batches(seed)
    mean, var, count, weights = _fold_all(batches, shape=(3,))
    everything = np.concatenate(batches)
    np.testing.assert_allclose(mean.numpy(), everything.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(var.numpy(), everything.var(0), rtol=1e-10)  # numpy's var: biased, as here
    assert float(count) == len(everything) == 55
    seen = np.cumsum([len(b) for b in batches])
    assert weights == pytest.approx((np.array([len(b) for b in batches]) / seen).tolist())  # n / (count + n)


@pytest.mark.parametrize("decay", [0.5, 0.9, 0.99])
def test_fold_moments_with_decay_equals_numpys_weighted_moments(decay):
    """A batch k batches old weighs decay**k per sample: numpy's weighted mean and
    (biased) weighted variance of the samples, and a count that is the sum of the weights."""
    batches = _batches(3, sizes=(4, 9, 2, 16, 6, 11))
    mean, var, count, _ = _fold_all(batches, decay=decay, shape=(3,))
    x = np.concatenate(batches)
    w = np.concatenate([np.full(len(b), decay ** (len(batches) - 1 - i)) for i, b in enumerate(batches)])
    expected_mean = np.average(x, axis=0, weights=w)
    np.testing.assert_allclose(mean.numpy(), expected_mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(var.numpy(), np.average((x - expected_mean) ** 2, axis=0, weights=w), rtol=1e-10)
    assert float(count) == pytest.approx(w.sum())
    # and it is not the all-time statistics: the window weighs the old batches down
    all_time, _, _, _ = _fold_all(batches, shape=(3,))
    assert not np.allclose(mean.numpy(), all_time.numpy())


def test_fold_moments_by_hand_with_decay():
    mean, var, count = torch.zeros(()), torch.ones(()), torch.zeros((), dtype=torch.float64)
    fold_moments(mean, var, count, torch.tensor(0.0), torch.tensor(1.0), 4)  # 4 samples, mean 0, var 1
    w = fold_moments(mean, var, count, torch.tensor(6.0), torch.tensor(2.0), 2, decay=0.5)  # past weighs 4 * 0.5 = 2
    assert float(count) == 4.0 and float(w) == 0.5 and w.dtype == mean.dtype
    # two equal-weight groups: mean 3, variance 0.5 * 1 + 0.5 * 2 + 0.5 * 0.5 * 6 ** 2
    assert float(mean) == pytest.approx(3.0) and float(var) == pytest.approx(1.5 + 9.0)


def test_the_first_batch_replaces_the_initial_moments():
    """Unlike TorchRL's ``RunningMeanStd`` (a count of epsilon, a variance of one), the
    buffers' starting values do not mix into the first batch, with or without decay."""
    x = torch.tensor([2.0, 4.0, 9.0], dtype=torch.float64)
    for decay in (None, 0.5):
        for start in ((0.0, 1.0), (100.0, 50.0)):
            mean, var, count = _buffers(mean=start[0], var=start[1])
            w = fold_moments(mean, var, count, x.mean(), x.var(unbiased=False), 3, decay=decay)
            assert (float(w), float(count)) == (1.0, 3.0)
            assert float(mean) == pytest.approx(5.0) and float(var) == pytest.approx(np.var([2.0, 4.0, 9.0]))


def test_fold_moments_in_float32_buffers_stays_close_to_numpy():
    """RunningObsNorm keeps float32 buffers (per pixel): the update stays in their dtype."""
    batches = _batches(4, sizes=(64, 64, 128, 32), features=5)
    mean, var, count, weights = _fold_all(batches, shape=(5,), dtype=torch.float32)
    assert mean.dtype == var.dtype == torch.float32 and count.dtype == torch.float64
    everything = np.concatenate(batches)
    np.testing.assert_allclose(mean.numpy(), everything.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(var.numpy(), everything.var(0), rtol=1e-5)


def _exploration():
    return load_script("benchmarks/exploration.py")


def test_aggregate_reports_the_iqm_of_the_seeds_final_values(tmp_path):
    """What the README's tables print: per seed, the final value (cells: the last row; success: the mean of
    the last 10 rows); over seeds, their IQM (floor(n / 4) seeds dropped at each end) and an interval
    inside the seeds' range."""
    mod = _exploration()
    finals = [5.0, 40.0, 7.0, 300.0, 6.0, 8.0, 1.0]  # sorted: 1, 5, 6, 7, 8, 40, 300: the IQM drops 1 and 300
    for seed, last in enumerate(finals):
        run = mod.run_dir(tmp_path, "multiroom", "ppo", seed)
        scalars = run / "csv" / "scalars"
        (scalars / "train").mkdir(parents=True)
        (scalars / "time").mkdir()
        (scalars / "train" / "cells_visited.csv").write_text(f"1024,{last / 2}\n2048,{last}\n")
        success = [0.0] * 5 + [1.0] * (seed % 3) + [0.5] * 7  # 12 to 14 rows: the last 10 are read
        (scalars / "train" / "success_rate.csv").write_text("".join(f"{i},{v}\n" for i, v in enumerate(success)))
        (scalars / "time" / "sps.csv").write_text("2048,100.0\n")
        (run / "config.json").write_text(json.dumps({"env": "multiroom", "novelty": "none", "seed": seed}))
    res = mod.aggregate(tmp_path, "multiroom")["ppo"]
    assert res["seeds"] == 7 and res["frames"] == 2048
    cells = res["train/cells_visited"]
    assert cells["per_seed"] == finals and cells["iqm"] == pytest.approx((5 + 6 + 7 + 8 + 40) / 5)
    assert cells["iqm"] != pytest.approx(np.mean(finals)) and cells["iqm"] != pytest.approx(np.median(finals))
    assert 1.0 <= cells["ci_low"] < cells["iqm"] < cells["ci_high"] <= 300.0
    last10 = [np.mean(([0.0] * 5 + [1.0] * (s % 3) + [0.5] * 7)[-10:]) for s in range(7)]
    assert res["train/success_rate"]["per_seed"] == pytest.approx(last10)
    assert res["train/success_rate"]["iqm"] == pytest.approx(_iqm_by_hand(last10))
