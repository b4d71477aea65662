"""Post-hoc ground-truth stages: debounced, non-decreasing, regressions only with a reason."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.sim.collect import CollectConfig, run_episode
from chi0.sim.stages import StageSegment, check_labels, check_segments, debounce, ground_truth_stages


def test_one_frame_flicker_is_absorbed() -> None:
    raw = np.array([0] * 30 + [1, 1, 1, 0, 1, 1] + [1] * 20)
    labels, segs = ground_truth_stages(raw)
    assert [(s.stage, s.start, s.end) for s in segs] == [(0, 0, 30), (1, 30, 56)]
    assert np.all(np.diff(labels) >= 0)
    # a forward blip before the real transition too
    raw = np.array([0] * 10 + [1] + [0] * 10 + [1] * 10)
    assert [(s.stage, s.start, s.end) for s in debounce(raw)] == [(0, 0, 21), (1, 21, 31)]


def test_long_unexplained_regression_is_raised_explained_one_is_its_own_segment() -> None:
    raw = np.array([0] * 20 + [1] * 20 + [0] * 15 + [1] * 20)
    labels, segs = ground_truth_stages(raw)  # no drop: a detector artefact
    assert np.all(np.diff(labels) >= 0) and len(segs) == 2
    labels, segs = ground_truth_stages(raw, drops=[(44, "box")])
    assert [(s.stage, s.start, s.end) for s in segs] == [(0, 0, 20), (1, 20, 40), (0, 40, 55), (1, 55, 75)]
    assert segs[2].reason == "box dropped at frame 44" and not segs[3].reason
    check_segments(segs, len(raw))
    # a drop long before the regression does not explain it
    _, segs = ground_truth_stages(raw, drops=[(5, "box")])
    assert len(segs) == 2


def test_check_segments_rejects_gaps_and_unexplained_regressions() -> None:
    with pytest.raises(ValueError, match="without a reason"):
        check_segments([StageSegment(1, 0, 5), StageSegment(0, 5, 9)], 9)
    with pytest.raises(ValueError, match="continue at frame"):
        check_segments([StageSegment(0, 0, 5), StageSegment(1, 6, 9)], 9)
    with pytest.raises(ValueError, match="episode has"):
        check_segments([StageSegment(0, 0, 5)], 9)


def _assert_labels_clean(ep: dict) -> None:
    check_labels(ep["stage_index"], [StageSegment(**d) for d in ep["info"]["stage_segments"]],
                 ep["stage_progress_gt"])


def test_check_labels_rejects_flicker_and_unexplained_progress_falls() -> None:
    segs = [StageSegment(0, 0, 10), StageSegment(1, 10, 12), StageSegment(2, 12, 30)]
    with pytest.raises(ValueError, match="shorter than 5"):
        check_labels(np.repeat([0, 1, 2], [10, 2, 18]), segs, np.linspace(0, 1, 30))
    segs = [StageSegment(0, 0, 10), StageSegment(1, 10, 30)]
    progress = np.r_[np.linspace(0, 0.5, 10), np.linspace(0.5, 1, 20)]
    progress[20] = 0.1
    with pytest.raises(ValueError, match=r"falls at frames \[20\]"):
        check_labels(np.repeat([0, 1], [10, 20]), segs, progress)


def test_transfer_cube_seed_5_has_no_flicker() -> None:
    """The reported defect: seed 5's stage_index read 1,1,1,0,1,1 around frame 154."""
    ep = run_episode(CollectConfig(task="transfer_cube", seed=5), 0)
    assert np.all(np.diff(ep["stage_index"]) >= 0) and ep["info"]["stage_regressions"] == 0
    assert np.all(np.diff(ep["stage_progress_gt"]) > 0)
    _assert_labels_clean(ep)


def test_a_real_drop_is_recorded_as_a_regression_with_its_reason() -> None:
    ep = run_episode(CollectConfig(task="transfer_cube", operators="worse:1", max_steps=800, seed=1), 0)
    _assert_labels_clean(ep)
    regressions = [d for d in ep["info"]["stage_segments"] if d["reason"]]
    assert ep["info"]["operator_drops"] >= 1 and regressions
    assert "box dropped" in regressions[0]["reason"]


@pytest.mark.slow
@pytest.mark.evidence  # `pytest -m evidence tests/sim/test_stages.py`; per-seed figures, resumable:
# benchmarks/stage_labels_evidence.py (the same protocol and checks)
@pytest.mark.timeout(3600)  # a handover_bin task took 29 min on the shared machine (the suite's default is 600 s)
@pytest.mark.parametrize("task", ["transfer_cube", "insertion", "handover_bin", "transfer_cube_mirrored",
                                  "insertion_mirrored", "handover_bin_mirrored", "towel_fold", "towel_fold_mirrored"])
def test_stage_labels_clean_over_200_seeds(task: str) -> None:
    """200 seeds per task (state mode, no rendering, ≈ 1.5 min per short task and ≈ 9 min per
    handover_bin task on one core). Every fourth seed runs a worse operator, whose drops exercise
    the explained-regression path. The flawless expert's successful episodes visit the stages in
    order; a regression there needs a real scene event (in handover_bin a binned cube can be knocked
    onto the table) and stays rare."""
    regressions = 0
    flawless_with_regression = []
    for i in range(200):
        worse = i % 4 == 3
        ep = run_episode(CollectConfig(task=task, episodes=200, seed=0, operators="worse:1" if worse else None,
                                       extra_steps_after_success=0), i)
        _assert_labels_clean(ep)
        regressions += ep["info"]["stage_regressions"]
        if not worse and ep["info"]["success"]:
            if ep["info"]["stage_regressions"]:
                flawless_with_regression.append((i, [d["reason"] for d in ep["info"]["stage_segments"] if d["reason"]]))
            else:
                assert np.all(np.diff(ep["stage_index"]) >= 0) and np.all(np.diff(ep["stage_progress_gt"]) > 0)
    assert len(flawless_with_regression) <= 3, flawless_with_regression  # <= 2 % of the 150 expert seeds
    assert regressions > 0  # the operators' drops did send some episodes back, with reasons


def test_dagger_labels_use_the_same_cleaning() -> None:
    """Heuristic/standard DAgger records the scene's stage; its labels are cleaned the same way."""
    from types import SimpleNamespace

    from chi0.dagger.collect import _label_progress

    class Recorder:
        def __init__(self) -> None:
            self.features = {"stage_index": {}, "stage_progress_gt": {}, "progress_gt": {}}
            self.columns: dict[str, np.ndarray] = {}

        def set_column(self, name: str, values: np.ndarray) -> None:
            self.columns[name] = np.asarray(values)

    ep = SimpleNamespace(stages=[0] * 20 + [1, 1, 0, 1] + [1] * 20, drops=[], recorder=Recorder())
    _label_progress(ep, "transfer_cube")
    assert np.all(np.diff(ep.recorder.columns["stage_index"]) >= 0)
    assert np.all(np.diff(ep.recorder.columns["stage_progress_gt"]) > 0)
