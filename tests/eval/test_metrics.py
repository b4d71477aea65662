"""Metric functions against hand-computed examples, standard errors included."""

from __future__ import annotations

import math

import numpy as np
import pytest

from chi0.eval.metrics import average_score, mean_se, retry_cost, success_rate, throughput


def test_success_rate_and_its_sample_standard_error() -> None:
    # 3 successes in 4 trials: p = 75 %; per-trial values 100,100,100,0 have sample variance
    # ((25² * 3) + 75²) / 3 = 2500, std 50, SE = 50 / 2 = 25 — equal to 100*sqrt(.75*.25/3).
    est = success_rate([True, True, False, True])
    assert est.n == 4
    assert est.mean == pytest.approx(75.0)
    assert est.se == pytest.approx(25.0)
    assert est.se == pytest.approx(100 * math.sqrt(0.75 * 0.25 / 3))


def test_success_rate_extremes_have_zero_se_and_single_trial_has_none() -> None:
    assert success_rate([True] * 5).se == 0.0
    assert success_rate([False] * 5).mean == 0.0
    one = success_rate([True])
    assert one.mean == 100.0 and math.isnan(one.se)
    assert one.to_dict()["se"] is None


def test_throughput_is_a_ratio_of_totals_with_delta_method_se() -> None:
    # Two successes in 3 trials of 60 s, 120 s, 180 s: 2 tasks in 360 s = 20 tasks/hour.
    succ = [True, False, True]
    dur = [60.0, 120.0, 180.0]
    est = throughput(succ, dur)
    assert est.mean == pytest.approx(20.0)
    # By hand: R = (2/3)/120 = 1/180 per s; d = x - R*y = [1-1/3, 0-2/3, 1-1] = [2/3, -2/3, 0]
    # s_d² = (4/9 + 4/9 + 0)/2 = 4/9, s_d = 2/3; SE = 3600 * (2/3) / (120 * sqrt 3)
    assert est.se == pytest.approx(3600 * (2 / 3) / (120 * math.sqrt(3)))
    assert est.se == pytest.approx(11.547005, rel=1e-6)


def test_throughput_counts_failed_time_and_rejects_zero_time() -> None:
    only_success = throughput([True], [100.0])
    with_failure = throughput([True, False], [100.0, 100.0])
    assert with_failure.mean == pytest.approx(only_success.mean / 2)
    with pytest.raises(ValueError, match="0 s"):
        throughput([True, False], [0.0, 0.0])
    with pytest.raises(ValueError, match="2 successes but 3 durations"):
        throughput([True, False], [1.0, 2.0, 3.0])


def test_throughput_se_matches_a_bootstrap_estimate_roughly() -> None:
    rng = np.random.default_rng(0)
    n = 400
    succ = rng.random(n) < 0.6
    dur = np.where(succ, rng.uniform(40, 80, n), 180.0)
    est = throughput(succ, dur)
    boots = []
    for _ in range(400):
        idx = rng.integers(0, n, n)
        boots.append(3600 * succ[idx].sum() / dur[idx].sum())
    assert est.se == pytest.approx(np.std(boots), rel=0.2)


def test_retry_cost_and_average_score() -> None:
    rc = retry_cost([0, 2, 4])
    assert rc.mean == pytest.approx(2.0)
    assert rc.se == pytest.approx(2.0 / math.sqrt(3))  # sample std of 0,2,4 is 2
    sc = average_score([100, 40, 60, 0])
    assert sc.mean == pytest.approx(50.0)
    assert sc.se == pytest.approx(np.std([100, 40, 60, 0], ddof=1) / 2)
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        average_score([120])


def test_bad_inputs_are_named() -> None:
    with pytest.raises(ValueError, match="retry_cost: no trials"):
        retry_cost([])
    with pytest.raises(ValueError, match="finite"):
        mean_se([1.0, float("nan")])


def test_estimate_format() -> None:
    assert success_rate([True, False]).format(1) == "50.0 ± 50.0"
    assert success_rate([True]).format(1) == "100.0 ± n/a"
