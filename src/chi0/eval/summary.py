"""The one trial summariser: trials → the paper's four metrics (SR, throughput, retry cost, score).

Every job that evaluates by trial records — `chi0 eval report` (one summary per task and variant),
the recipe's arms, DAgger evidence, Model Arithmetic's simulated check — summarises here, with one
rule: mean ± SE over the trials (`chi0.eval.metrics`, SE undefined below two), and one score rule:

- with a rubric (`chi0 eval report` resolves the task's), every trial is scored from its milestones
  (a recorded score that disagrees is warned about and replaced);
- without one, the recorded scores are used, and a trial without a score is left out of the score
  (which is None when no trial has one) rather than counted as 0.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from chi0.eval.metrics import (
    METRICS,
    Estimate,
    average_score,
    mean_duration,
    retry_cost,
    success_rate,
    throughput,
)
from chi0.eval.records import TrialRecord, read_many
from chi0.eval.rubrics import Rubric
from chi0.utils import get_logger

__all__ = ["TrialSummary", "summarise_records", "summarise_trials"]

log = get_logger(__name__)


@dataclass(frozen=True)
class TrialSummary:
    """The four metrics of a set of trials, and where their score came from."""

    n: int
    successes: int
    operating_hours: float
    success_rate: Estimate
    throughput: Estimate
    retry_cost: Estimate
    average_score: Estimate | None
    score_source: str  # "rubric:<name>", "recorded" or "none"
    duration: Estimate | None = None  # seconds per trial, success or not

    def metrics(self) -> dict[str, dict[str, Any] | None]:
        """Each metric as `{"mean", "se", "n"}` (None for a score no trial has)."""
        return {name: None if (est := getattr(self, name)) is None else est.to_dict() for name in METRICS}


def _scores(items: Sequence[tuple[str, TrialRecord]], rubric: Rubric | None) -> tuple[list[float], str]:
    if rubric is not None:
        scores = []
        for origin, rec in items:
            s = rubric.score(rec.milestones, where=origin)
            if rec.score is not None and abs(rec.score - s) > 1e-6:
                log.warning("%s: recorded score %g differs from rubric %r score %g; using the rubric",
                            origin, rec.score, rubric.name, s)
            scores.append(s)
        return scores, f"rubric:{rubric.name}"
    recorded = [float(rec.score) for _, rec in items if rec.score is not None]
    return recorded, "recorded" if recorded else "none"


def summarise_trials(items: Sequence[tuple[str, TrialRecord]], *, rubric: Rubric | None = None,
                     label: str = "") -> TrialSummary:
    """The metrics of trials paired with their origins (`file:line`), scored by the module's rule.

    `label` (e.g. "task 'x', variant 'y'") names the group in errors, after the first trial's origin.
    """
    if not items:
        raise ValueError(f"{label or 'summary'}: no trial records to summarise")
    recs = [rec for _, rec in items]
    succ = [r.success for r in recs]
    dur = [r.duration_s for r in recs]
    hours = float(sum(dur)) / 3600.0
    if hours <= 0:
        raise ValueError(f"{items[0][0]}: {label + ': ' if label else ''}every duration_s is 0, so throughput is "
                         "undefined; record trial durations in seconds")
    scores, source = _scores(items, rubric)
    return TrialSummary(n=len(recs), successes=int(sum(succ)), operating_hours=hours,
                        success_rate=success_rate(succ), throughput=throughput(succ, dur),
                        retry_cost=retry_cost([r.retries for r in recs]),
                        average_score=average_score(scores) if scores else None, score_source=source,
                        duration=mean_duration(dur))


def summarise_records(records_path: str | os.PathLike[str] | list[str | os.PathLike[str]]) -> dict[str, Any]:
    """SR / throughput / retry cost / score (mean ± SE) of one trial-record file, or of the
    trials of several files pooled (recorded scores; no rubric)."""
    paths = records_path if isinstance(records_path, list) else [records_path]
    summary = summarise_trials(read_many(paths), label=str(records_path))
    return {**summary.metrics(), "trials": summary.n,
            "records": str(records_path) if not isinstance(records_path, list) else [str(p) for p in paths]}
