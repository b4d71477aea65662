"""The paper's four evaluation metrics, each as mean ± standard error over trials.

Standard errors (n trials; `s` is the sample standard deviation with n − 1 in the denominator):

- Success rate (%): p = 100·k/n; SE = s/√n of the per-trial 0/100 outcomes, which equals
  100·√(p̂(1 − p̂)/(n − 1)) with p̂ = k/n. The sample form (not the plug-in binomial
  √(p̂(1 − p̂)/n)) keeps one rule for every metric and is slightly more conservative.
- Throughput (successes per hour of operation): TP = 3600·Σ successᵢ / Σ durationᵢ, a ratio of
  means, so failed trials count in the operating time. SE by the delta method for a ratio
  estimator: with R = x̄/ȳ (x = success 0/1, y = duration in s) and dᵢ = xᵢ − R·yᵢ,
  SE = 3600·s_d / (ȳ·√n). Averaging per-trial rates xᵢ/yᵢ instead would let one short trial
  dominate and is undefined for zero-length trials.
- Retry cost (retries per episode): mean and s/√n of per-trial retries.
- Average score (0–100): mean and s/√n of per-trial rubric scores.

With fewer than two trials the SE is undefined and reported as NaN (null in JSON).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from chi0.utils.stats import mean_and_se

SECONDS_PER_HOUR = 3600.0


@dataclass(frozen=True)
class Estimate:
    """A metric over n trials: its mean and standard error."""

    mean: float
    se: float
    n: int

    def to_dict(self) -> dict[str, float | int | None]:
        d = asdict(self)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}

    def format(self, digits: int = 1) -> str:
        se = "n/a" if not math.isfinite(self.se) else f"{self.se:.{digits}f}"
        return f"{self.mean:.{digits}f} ± {se}"


def _as_array(values: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d sequence of per-trial values, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: no trials")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: per-trial values must be finite")
    return arr


def mean_se(values: Sequence[float] | np.ndarray, *, name: str = "metric") -> Estimate:
    """Mean and standard error s/√n (s with ddof=1) of per-trial values."""
    arr = _as_array(values, name)
    mean, se = mean_and_se(arr.tolist())
    return Estimate(mean, se, int(arr.size))


def success_rate(successes: Sequence[bool] | np.ndarray) -> Estimate:
    """Success rate in percent, SE = 100·√(p̂(1 − p̂)/(n − 1))."""
    arr = _as_array(np.asarray(successes, dtype=bool).astype(np.float64) * 100.0, "success_rate")
    return mean_se(arr, name="success_rate")


def throughput(successes: Sequence[bool] | np.ndarray, durations_s: Sequence[float] | np.ndarray) -> Estimate:
    """Tasks completed per hour of operation, 3600·Σx/Σy, with the delta-method SE of a ratio."""
    x = _as_array(np.asarray(successes, dtype=bool).astype(np.float64), "throughput successes")
    y = _as_array(durations_s, "throughput durations_s")
    if x.size != y.size:
        raise ValueError(f"throughput: {x.size} successes but {y.size} durations")
    if np.any(y < 0):
        raise ValueError("throughput: durations must be >= 0 seconds")
    n = x.size
    ybar = y.mean()
    if ybar <= 0:
        raise ValueError("throughput: total operating time is 0 s; durations are needed for throughput")
    ratio = x.mean() / ybar  # successes per second
    if n > 1:
        d = x - ratio * y
        se = float(SECONDS_PER_HOUR * d.std(ddof=1) / (ybar * math.sqrt(n)))
    else:
        se = math.nan
    return Estimate(float(SECONDS_PER_HOUR * ratio), se, n)


def retry_cost(retries: Sequence[int] | np.ndarray) -> Estimate:
    """Action retries per episode."""
    return mean_se(retries, name="retry_cost")


def average_score(scores: Sequence[float] | np.ndarray) -> Estimate:
    """Mean rubric score (0–100)."""
    arr = _as_array(scores, "average_score")
    if np.any(arr < 0) or np.any(arr > 100):
        raise ValueError("average_score: scores must lie in [0, 100]")
    return mean_se(arr, name="average_score")


def mean_duration(durations_s: Sequence[float] | np.ndarray) -> Estimate:
    """Seconds a trial took (success or not): beside SR, so a slower policy is visibly slower even when
    the trial limit lets it finish."""
    return mean_se(durations_s, name="duration")


METRICS = ("success_rate", "throughput", "retry_cost", "average_score", "duration")
METRIC_LABELS = {
    "success_rate": "Success rate (%)",
    "throughput": "Throughput (tasks/h)",
    "retry_cost": "Retry cost (retries/episode)",
    "average_score": "Average score (/100)",
    "duration": "Duration (s)",
}
HIGHER_IS_BETTER = {"success_rate": True, "throughput": True, "retry_cost": False, "average_score": True,
                    "duration": False}
