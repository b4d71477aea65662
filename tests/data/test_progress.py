"""Progress labels: DESIGN.md's stage formula and plain time progress (chi0.data.progress)."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.data.progress import progress_labels, stage_progress, time_progress


def test_progress_labels_follow_design_formula() -> None:
    stages = np.array([0, 0, 0, 0, 1, 1, 0, 0, 1, 1, 1, 1])
    stage_prog, time_prog = progress_labels(stages, 2)
    np.testing.assert_allclose(stage_prog[:4], 0.5 * np.array([0, 0.25, 0.5, 0.75]))
    np.testing.assert_allclose(stage_prog[4:6], 0.5 + 0.5 * np.array([0, 0.5]))
    np.testing.assert_allclose(stage_prog[6:8], [0, 0.25])  # a drop sends progress back
    np.testing.assert_allclose(stage_prog[8:], 0.5 + 0.5 * np.array([0, 0.25, 0.5, 0.75]))
    np.testing.assert_allclose(time_prog, np.arange(12) / 11, rtol=1e-6)
    assert progress_labels(np.array([0]), 2)[1].tolist() == [0.0]


def test_progress_is_increasing_and_below_one() -> None:
    idx = np.repeat([0, 1, 2, 3], [10, 1, 19, 20])  # stages start at frames 10, 11, 30
    p = stage_progress(idx, 4)
    assert np.all(np.diff(p) > 0) and p[0] == 0.0 and p[-1] < 1.0
    assert time_progress(1).tolist() == [0.0]


def test_stage_progress_rejects_out_of_range_index() -> None:
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        stage_progress(np.array([0, 1, 2]), 2)
