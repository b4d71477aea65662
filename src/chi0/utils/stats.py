"""Mean and standard error of the mean, the one summary every report in chi0 uses.

One rule everywhere (`chi0.eval.metrics` builds on it): SE = sample std (ddof=1) / √n, undefined
(NaN, null in JSON) below two values — one trial says nothing about the spread.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def mean_and_se(values: Iterable[float | None]) -> tuple[float, float]:
    """(mean, sample std / √n) over the finite values (None and NaN are skipped); NaN SE below two."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    se = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan
    return float(v.mean()), se


def format_pm(metric: dict | None, digits: int = 1) -> str:
    """`{"mean": m, "se": s}` as "m ± s" ("—" when missing, "n/a" for an undefined SE)."""
    if not metric or metric.get("mean") is None:
        return "—"
    se = metric.get("se")
    se_s = "n/a" if se is None or not math.isfinite(float(se)) else f"{float(se):.{digits}f}"
    return f"{float(metric['mean']):.{digits}f} ± {se_s}"


def trial_table(rows: dict[str, dict], first: tuple[str, ...] = ("model",),
                extra: dict[str, list[str]] | None = None) -> list[str]:
    """Markdown table lines: SR, throughput, retries, score (mean ± SE) per row.

    `extra[name]` gives the values of the leading columns after the row name (`first[1:]`)."""
    head = [*first, "SR %", "throughput /h", "retries", "score"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in rows.items():
        cells = [name, *((extra or {}).get(name, []))]
        cells += [format_pm(m.get("success_rate")), format_pm(m.get("throughput")),
                  format_pm(m.get("retry_cost"), 2), format_pm(m.get("average_score"))]
        lines.append("| " + " | ".join(cells) + " |")
    return lines
