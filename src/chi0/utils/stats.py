"""Mean and standard error of the mean, the one summary every report in chi0 uses.

One rule everywhere (`chi0.eval.metrics` builds on it): SE = sample std (ddof=1) / √n, undefined
(NaN, null in JSON) below two values — one trial (or one seed) says nothing about the spread. One
spelling: a figure is `{"mean": m, "se": s}`; a flat table row carries figure `x` beside `x_se`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from chi0.utils.markdown import markdown_table


def mean_and_se(values: Iterable[float | None]) -> tuple[float, float]:
    """(mean, sample std / √n) over the finite values (None and NaN are skipped); NaN SE below two."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    se = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan
    return float(v.mean()), se


def se_of(metric: Mapping[str, Any] | None) -> float:
    """The SE of a figure `{"mean": m, "se": s}` (the one spelling of the key), NaN where it is undefined
    (fewer than two values: null in JSON) or missing."""
    se = None if metric is None else metric.get("se")
    return math.nan if se is None else float(se)


def format_pm(metric: dict | None, digits: int = 1) -> str:
    """`{"mean": m, "se": s}` as "m ± s" ("—" when missing, "n/a" for an undefined SE)."""
    if not metric or metric.get("mean") is None:
        return "—"
    se = se_of(metric)
    se_s = "n/a" if not math.isfinite(se) else f"{se:.{digits}f}"
    return f"{float(metric['mean']):.{digits}f} ± {se_s}"


def trial_table(rows: dict[str, dict], first: tuple[str, ...] = ("model",),
                extra: dict[str, list[str]] | None = None) -> list[str]:
    """Markdown table lines: SR, throughput, duration, retries, score (mean ± SE) per row.

    `extra[name]` gives the values of the leading columns after the row name (`first[1:]`)."""
    head = [*first, "SR %", "throughput /h", "duration s", "retries", "score"]
    return markdown_table(head, ([name, *((extra or {}).get(name, [])), format_pm(m.get("success_rate")),
                                  format_pm(m.get("throughput")), format_pm(m.get("duration")),
                                  format_pm(m.get("retry_cost"), 2),
                                  format_pm(m.get("average_score"))] for name, m in rows.items()))
