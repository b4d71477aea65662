"""One trial-record file (or several pooled) summarised as the paper's four metrics.

Every job that evaluates by trial records — the recipe's arms, DAgger evidence, Model
Arithmetic's simulated check — summarises them here, with one rule: mean ± SE over the trials
(`chi0.eval.metrics`), and a trial without a score is not scored (it is left out of the average
score, which is None when no trial has one) rather than counted as 0.
"""

from __future__ import annotations

import os
from typing import Any

from chi0.eval.metrics import average_score, retry_cost, success_rate, throughput
from chi0.eval.records import read_records

__all__ = ["summarise_records"]


def summarise_records(records_path: str | os.PathLike[str] | list[str | os.PathLike[str]]) -> dict[str, Any]:
    """SR / throughput / retry cost / score (mean ± SE) of one trial-record file, or of the
    trials of several files pooled."""
    paths = records_path if isinstance(records_path, list) else [records_path]
    recs = [r for p in paths for r in read_records(p)]
    scores = [r.score for r in recs if r.score is not None]
    return {"success_rate": success_rate([r.success for r in recs]).to_dict(),
            "throughput": throughput([r.success for r in recs], [r.duration_s for r in recs]).to_dict(),
            "retry_cost": retry_cost([r.retries for r in recs]).to_dict(),
            "average_score": average_score(scores).to_dict() if scores else None, "trials": len(recs),
            "records": str(records_path) if not isinstance(records_path, list) else [str(p) for p in paths]}
