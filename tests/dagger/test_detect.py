"""Failure detector: no progress for N ticks, K failed grasps in a row, or an advantage estimator."""

from __future__ import annotations

import pytest

from chi0.dagger.detect import DetectorConfig, FailureDetector


def test_no_progress_fires_after_patience_and_progress_resets_it():
    det = FailureDetector(DetectorConfig(patience=5))
    fired = [det.update({}, {"score": 0, "stage": 0}) for _ in range(5)]
    assert fired == [None] * 5  # the first tick sets the baseline, 4 more without progress
    det.reset()
    assert det.update({}, {"score": 0}) is None
    for t in range(1, 4):
        assert det.update({}, {"score": 0, "stage": t}) is None  # rising: never fires
    reasons = [det.update({}, {"score": 0, "stage": 3}) for _ in range(5)]
    assert reasons[:4] == [None] * 4 and reasons[4] == "no_progress"
    assert det.update({}, {"score": 100}) == "no_progress"  # latched until reset


def test_failed_grasps_in_a_row():
    det = FailureDetector(DetectorConfig(patience=10_000, max_failed_grasps=3))
    det.update({}, {"score": 0, "retries": 0})
    for r in (1, 2, 3):
        assert det.update({}, {"score": 0, "retries": r}) is None
    assert det.update({}, {"score": 0, "retries": 4}) == "failed_grasps"
    # a grasp that makes progress restarts the count
    det = FailureDetector(DetectorConfig(patience=10_000, max_failed_grasps=3))
    for r in (0, 1, 2, 3):
        det.update({}, {"score": 0, "retries": r})
    det.update({}, {"score": 20, "retries": 3})
    assert det.update({}, {"score": 20, "retries": 6}) is None
    assert det.update({}, {"score": 20, "retries": 7}) == "failed_grasps"


def test_advantage_estimator_replaces_the_milestone_signal():
    calls = []

    def advantage(then, now):
        calls.append((then["t"], now["t"]))
        return 0.5 if now["t"] < 20 else 0.0  # progress until tick 20, then stuck

    det = FailureDetector(DetectorConfig(patience=4, advantage_every=1), advantage_fn=advantage)
    out = [det.update({"t": t}, {"score": 0}) for t in range(30)]
    assert out.index("no_progress") == 20
    assert calls[0] == (0, 4)  # compares the observation `patience` ticks back with now


def test_bad_patience():
    with pytest.raises(ValueError, match="patience"):
        FailureDetector(DetectorConfig(patience=0))
