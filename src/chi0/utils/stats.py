"""Mean and standard error of the mean, the one summary every report in chi0 uses."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def mean_and_se(values: Iterable[float | None]) -> tuple[float, float]:
    """(mean, sample std / √n) over the finite values; (nan, nan) when there are none, SE 0 for one."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    se = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else 0.0
    return float(v.mean()), se
