"""MSTD, SFR and fidelity against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.advantage.metrics import cumulative_value, mstd, sfr, signal_metrics, spearman


def test_mstd_and_sfr_hand_computed() -> None:
    x = np.array([0.0, 0.1, 0.1, 0.4, 0.395])
    # diffs 0.1, 0, 0.3, -0.005 -> squares 0.01, 0, 0.09, 0.000025
    assert mstd(x) == pytest.approx((0.01 + 0 + 0.09 + 0.000025) / 4)
    assert sfr(x, 0.01) == pytest.approx(2 / 4)
    assert sfr(x, 0.1) == pytest.approx(3 / 4)  # |0.1| <= 0.1 counts


def test_metrics_never_pair_frames_across_episodes() -> None:
    a, b = np.array([0.0, 0.0]), np.array([1.0, 1.0])
    assert mstd([a, b]) == 0.0 and sfr([a, b]) == 1.0
    assert mstd(np.concatenate([a, b])) == pytest.approx(1 / 3)


def test_cumulative_value_and_spearman() -> None:
    adv = np.array([0.5, 0.5, -0.5, 1.0])
    assert cumulative_value(adv, 2).tolist() == pytest.approx([0.25, 0.5, 0.25, 0.75])
    assert cumulative_value(adv, 2, 2.0).tolist() == pytest.approx([0.125, 0.25, 0.125, 0.375])
    assert spearman(np.arange(5), np.arange(5) ** 2) == pytest.approx(1.0)
    assert np.isnan(spearman(np.ones(5), np.arange(5)))


def test_constant_signal_is_stable_but_not_faithful() -> None:
    gt_p = [np.linspace(0, 1, 20)]
    gt_a = [np.linspace(0, 1, 20) ** 2]
    gt_i = [gt_a[0] > 0.5]
    const = signal_metrics([np.zeros(20)], [np.zeros(20, bool)], gt_p, gt_a, gt_i, interval=5)
    assert const["mstd"] == 0.0 and const["sfr"] == 1.0
    assert np.isnan(const["progress_spearman"]) and np.isnan(const["advantage_spearman"])
    assert const["indicator_agreement"] == pytest.approx(np.mean(~gt_i[0]))
    good = signal_metrics(gt_a, gt_i, gt_p, gt_a, gt_i, interval=5)
    assert good["progress_spearman"] == pytest.approx(1.0) and good["indicator_agreement"] == 1.0


def test_interior_metrics_leave_out_the_rescaled_end() -> None:
    x = np.concatenate([np.zeros(10), [0.0, 0.5, -0.5]])  # noisy only in the last 3 frames
    fig = signal_metrics([x], [x > 0], [np.arange(13.0)], [x], [x > 0], interval=3)
    assert fig["mstd"] > 0 and fig["mstd_interior"] == 0.0 and fig["sfr_interior"] == 1.0
