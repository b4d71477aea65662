"""Post-hoc ground-truth stages: contiguous, non-decreasing segments with explained regressions.

The stage an expert (or the scene reader) reports at each control step comes from contact
detection, and contacts flicker: a cube held between two pads loses one pad's contact for a
step, the expert's "holding" test fails, and the raw stage reads 1,1,1,0,1,1. Stage Advantage
regresses progress *within* a stage, so such a blip becomes a spurious 0 -> 1 restart of the
progress label. Ground truth is therefore cleaned after the episode, when the whole sequence
is known:

1. **Debounce**: a run of one stage shorter than `min_run` frames is absorbed into the run
   before it (the first run into the one after it).
2. **Monotone unless explained**: a run whose stage is below the current level is kept only
   when the scene explains it — an object that had been lifted landed back on the table
   (a drop event, `info["drops"]`) during the preceding higher run or this run. It then
   becomes its own segment with the reason ("box dropped at frame 212"). Any other backward
   step is a detector artefact and is raised to the current level.

The result is a list of `StageSegment`s covering the episode; between explained regressions
the stages never decrease.

**Live** (`LiveStages`, behind the env's `info["stage"]`): the same two rules, applied causally,
one step at a time. A new stage is reported once the detector has read it for `min_run`
consecutive steps (a shorter run is flicker and never shows), and a lower one only when a drop
was seen since the reported segment began; the segment then counts from the frame its run
started, so `info["stage_progress"]` catches up with the time already spent in it. The price of
not seeing the future is a lag: a transition shows `min_run - 1` steps after the post-hoc label
places it (more when flicker interrupts the new run). The first segment is provisional until
the detector has held it `min_run` steps, so a start-of-episode blip gives way in either
direction. Post-hoc labels are built from the raw readings (`info["stage_raw"]`), never from the
live stage, so the lag does not reach the datasets.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

DEFAULT_MIN_RUN = 5  # frames (0.1 s at 50 Hz): shorter runs are contact flicker, not a stage


@dataclass
class StageSegment:
    """Frames [start, end) spent in `stage`; `reason` says why a segment goes backwards ("" otherwise)."""

    stage: int
    start: int
    end: int
    reason: str = ""

    @property
    def length(self) -> int:
        return self.end - self.start

    def to_dict(self) -> dict[str, int | str]:
        return asdict(self)


def runs_of(stages: np.ndarray) -> list[StageSegment]:
    """Maximal runs of equal values."""
    stages = np.asarray(stages, dtype=np.int64).reshape(-1)
    if stages.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(stages)) + 1
    starts = np.r_[0, cuts]
    ends = np.r_[cuts, stages.size]
    return [StageSegment(int(stages[s]), int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def _merge_equal(segs: list[StageSegment]) -> list[StageSegment]:
    out: list[StageSegment] = []
    for seg in segs:
        if out and out[-1].stage == seg.stage and not seg.reason:
            out[-1].end = seg.end
        else:
            out.append(StageSegment(seg.stage, seg.start, seg.end, seg.reason))
    return out


def debounce(stages: np.ndarray, min_run: int = DEFAULT_MIN_RUN) -> list[StageSegment]:
    """Runs of `stages` with every run shorter than `min_run` absorbed into its predecessor."""
    segs = runs_of(stages)
    while len(segs) > 1:
        short = [i for i, s in enumerate(segs) if s.length < min_run]
        if not short:
            break
        i = min(short, key=lambda k: (segs[k].length, k))  # shortest first: a blip inside a blip
        if i == 0:
            segs[1].start = segs[0].start
            del segs[0]
        else:
            segs[i - 1].end = segs[i].end
            del segs[i]
        segs = _merge_equal(segs)
    return segs


def ground_truth_stages(stages: Sequence[int] | np.ndarray, drops: Sequence[tuple[int, str]] = (),
                        min_run: int = DEFAULT_MIN_RUN) -> tuple[np.ndarray, list[StageSegment]]:
    """Clean raw per-frame stages into (per-frame stage_index, segments).

    `drops`: (frame, object) for each time an object that had been lifted landed on the table
    (the env's `info["drops"]` after the step taken at that frame). Only these explain a return
    to an earlier stage.
    """
    raw = np.asarray(stages, dtype=np.int64).reshape(-1)
    segs = debounce(raw, min_run)
    out: list[StageSegment] = []
    for seg in segs:
        if out and seg.stage < out[-1].stage:
            window_start = out[-1].start
            why = [(t, obj) for t, obj in drops if window_start <= t < seg.end]
            if why:
                t, obj = why[0]
                seg = StageSegment(seg.stage, seg.start, seg.end, f"{obj} dropped at frame {t}")
            else:
                seg = StageSegment(out[-1].stage, seg.start, seg.end)
        out.append(seg)
    out = _merge_equal(out)
    labels = np.empty(raw.size, dtype=np.int64)
    for seg in out:
        labels[seg.start:seg.end] = seg.stage
    return labels, out


class LiveStages:
    """The post-hoc rules (debounce, monotone unless a drop explains it) as a causal filter.

    `update(raw, drops)` takes the detector's stage after a step and the objects that landed on
    the table at that step, and returns the stage to report. See the module docstring for the
    lag this costs.
    """

    def __init__(self, min_run: int = DEFAULT_MIN_RUN) -> None:
        self.min_run = int(min_run)
        self.frame = -1
        self.stage = 0
        self.start = 0  # first frame of the reported segment (back-dated to its raw run's start)
        self.reason = ""  # why the reported segment went backwards ("" otherwise)
        self.settled = False  # the first segment is provisional until its raw run lasts min_run steps
        self._raw: int | None = None
        self._raw_start = 0
        self._last_drop: tuple[int, str] | None = None

    @property
    def steps_in_stage(self) -> int:
        return self.frame - self.start

    def update(self, raw: int, drops: Sequence[str] = ()) -> int:
        self.frame += 1
        t, raw = self.frame, int(raw)
        if drops:
            self._last_drop = (t, str(drops[0]))
        if raw != self._raw:
            self._raw, self._raw_start = raw, t
        if t == 0:
            self.stage, self.start = raw, 0
        run = t - self._raw_start + 1
        if raw == self.stage:
            self.settled = self.settled or run >= self.min_run
        elif run >= self.min_run:
            if raw > self.stage or not self.settled:
                self._enter(raw, "")
            elif self._last_drop is not None and self._last_drop[0] >= self.start:
                dt, obj = self._last_drop
                self._enter(raw, f"{obj} dropped at frame {dt}")
        return self.stage

    def _enter(self, stage: int, reason: str) -> None:
        self.stage, self.start, self.reason, self.settled = stage, self._raw_start, reason, True


def check_segments(segments: Sequence[StageSegment], length: int) -> None:
    """Raise ValueError unless `segments` tile [0, length) and only explained segments go backwards."""
    pos = 0
    prev: StageSegment | None = None
    for seg in segments:
        if seg.start != pos or seg.end <= seg.start:
            raise ValueError(f"stage segments: {seg} does not continue at frame {pos}")
        if prev is not None and seg.stage == prev.stage and not seg.reason:
            raise ValueError(f"stage segments: {prev} and {seg} should be one segment")
        if prev is not None and seg.stage < prev.stage and not seg.reason:
            raise ValueError(f"stage segments: {seg} goes back from stage {prev.stage} without a reason")
        pos, prev = seg.end, seg
    if pos != length:
        raise ValueError(f"stage segments end at frame {pos}, the episode has {length}")


def check_labels(stage_index: np.ndarray, segments: Sequence[StageSegment], stage_progress_gt: np.ndarray,
                 min_run: int = DEFAULT_MIN_RUN) -> None:
    """Raise ValueError unless an episode's labels are clean: `segments` tile it (`check_segments`),
    `stage_index` follows them, only the first or an explained segment is shorter than `min_run`,
    and `stage_progress_gt` falls only where an explained regression starts."""
    stage_index = np.asarray(stage_index).reshape(-1)
    check_segments(segments, len(stage_index))
    for seg in segments:
        if np.any(stage_index[seg.start:seg.end] != seg.stage):
            raise ValueError(f"stage labels: stage_index differs from {seg}")
        if not seg.reason and seg.start != 0 and seg.length < min_run:
            raise ValueError(f"stage labels: {seg} is shorter than {min_run} frames (flicker)")
    falls = set((np.flatnonzero(np.diff(np.asarray(stage_progress_gt).reshape(-1)) < 0) + 1).tolist())
    unexplained = sorted(falls - {seg.start for seg in segments if seg.reason})
    if unexplained:
        raise ValueError(f"stage labels: stage_progress_gt falls at frames {unexplained} without a regression")
