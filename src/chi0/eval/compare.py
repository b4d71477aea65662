"""Paired comparisons of two variants: difference, 95 % interval, smallest detectable difference, verdict.

Why paired: trial i of every variant starts from the same seeded initial state and meets the
same perturbation draws (`chi0.sim` keeps a per-episode perturbation stream), so most of the
trial-to-trial luck cancels in the per-trial difference. The intervals use that pairing:

- **Success, one training seed** — exact conditional (McNemar) interval. Only discordant pairs
  carry information: with b pairs where A succeeds and B fails, c the reverse and n = b + c,
  b ~ Binomial(n, π). The Clopper–Pearson interval [π_lo, π_hi] of π maps to the success-rate
  difference (b − c)/N = (n/N)(2π − 1), giving [(n/N)(2π_lo − 1), (n/N)(2π_hi − 1)]. It
  excludes 0 exactly when the exact McNemar test rejects at the same level (each side at 2.5 %).
- **Score, retries, throughput (and success over several seeds)** — paired percentile bootstrap:
  trial indices are resampled jointly for both variants. Throughput is a ratio of sums
  (3600·Σ success / Σ duration), recomputed on each resample.
- **Several training seeds** — hierarchical bootstrap: resample seeds with replacement, then
  trials within each drawn seed, so the interval covers seed-to-seed variation as well as trial
  noise. Each seed's own difference and interval are kept for the report.

Smallest detectable difference: the true difference this run would find (interval excluding 0)
with 80 % power, ≈ (z₀.₉₇₅ + z₀.₈)·SE of the paired difference. When every pair agrees (SE 0)
it uses the SE of one discordant pair in N, the resolution of the run.

Verdicts (per comparison): *holds* when the interval excludes 0 in the claimed direction,
*fails* when it excludes 0 the other way, else *inconclusive*. A claim is *supported* when every
comparison holds, *contradicted* when any fails, *inconclusive* otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from chi0.eval.metrics import HIGHER_IS_BETTER, SECONDS_PER_HOUR

CONFIDENCE = 0.95
POWER = 0.80
BOOTSTRAP_RESAMPLES = 4000
PAIRED_METRICS = ("success_rate", "average_score", "retry_cost", "throughput")


@dataclass(frozen=True)
class PairedSample:
    """One training seed's paired trials: per-trial values of variant A and B, in trial order.

    `a_den` / `b_den`: per-trial denominators for ratio metrics (durations for throughput);
    None means a plain mean (denominator 1 per trial). `scale` multiplies the ratio (100 for
    success in percent, 3600 for throughput per hour).
    """

    a: np.ndarray
    b: np.ndarray
    a_den: np.ndarray | None = None
    b_den: np.ndarray | None = None
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.a.shape != self.b.shape or self.a.ndim != 1:
            raise ValueError(f"paired sample: A has shape {self.a.shape}, B {self.b.shape}; expected equal 1-d")
        if self.a.size == 0:
            raise ValueError("paired sample: no trials")
        for den in (self.a_den, self.b_den):
            if den is not None and den.shape != self.a.shape:
                raise ValueError(f"paired sample: denominator shape {den.shape}, expected {self.a.shape}")

    @property
    def n(self) -> int:
        return int(self.a.size)

    def _dens(self) -> tuple[np.ndarray, np.ndarray]:
        ones = np.ones_like(self.a, dtype=np.float64)
        return (ones if self.a_den is None else self.a_den), (ones if self.b_den is None else self.b_den)

    def difference(self) -> float:
        ad, bd = self._dens()
        return float(self.scale * (self.a.sum() / ad.sum() - self.b.sum() / bd.sum()))


@dataclass
class Comparison:
    """A ⟷ B on one metric: difference A − B, its interval, smallest detectable difference, status."""

    label: str
    metric: str
    a: float
    b: float
    diff: float
    low: float
    high: float
    mdd: float
    n_trials: int
    n_seeds: int
    method: str
    claimed: str  # "greater": the claim says A > B; "less": A < B
    status: str = ""
    per_seed: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.status:
            self.status = interval_status(self.low, self.high, self.claimed)

    def to_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}

    def format(self, digits: int = 3) -> str:
        def f(x: float) -> str:
            return "n/a" if not math.isfinite(x) else f"{x:.{digits}g}"

        return (f"{self.label}: {f(self.a)} vs {f(self.b)}, Δ {f(self.diff)} [{f(self.low)}, {f(self.high)}], "
                f"detectable ≥ {f(self.mdd)} ({self.status})")


def interval_status(low: float, high: float, claimed: str = "greater") -> str:
    """'holds' / 'fails' / 'inconclusive' for an interval of A − B and the claimed direction."""
    if claimed not in ("greater", "less"):
        raise ValueError(f"claimed: expected 'greater' or 'less', got {claimed!r}")
    if not (math.isfinite(low) and math.isfinite(high)):
        return "inconclusive"
    above, below = low > 0, high < 0
    if claimed == "greater":
        return "holds" if above else "fails" if below else "inconclusive"
    return "holds" if below else "fails" if above else "inconclusive"


def claim_verdict(comparisons: Sequence[Comparison | dict[str, Any]]) -> str:
    """supported = every comparison holds; contradicted = any fails; else inconclusive."""
    statuses = [c["status"] if isinstance(c, dict) else c.status for c in comparisons]
    if not statuses:
        return "inconclusive"
    if all(s == "holds" for s in statuses):
        return "supported"
    if any(s == "fails" for s in statuses):
        return "contradicted"
    return "inconclusive"


def _z_sum(confidence: float = CONFIDENCE, power: float = POWER) -> float:
    return float(stats.norm.ppf(1 - (1 - confidence) / 2) + stats.norm.ppf(power))


def exact_success_interval(a: Sequence[bool], b: Sequence[bool], *, confidence: float = CONFIDENCE,
                           scale: float = 100.0) -> tuple[float, float, float]:
    """(difference, low, high) of the paired success-rate difference A − B by the exact McNemar interval."""
    x = np.asarray(a, dtype=bool)
    y = np.asarray(b, dtype=bool)
    if x.shape != y.shape or x.size == 0:
        raise ValueError(f"exact_success_interval: A has {x.size} trials, B {y.size}; need equal and > 0")
    n_total = x.size
    wins = int(np.sum(x & ~y))
    losses = int(np.sum(~x & y))
    disc = wins + losses
    diff = scale * (wins - losses) / n_total
    if disc == 0:
        return diff, 0.0, 0.0
    alpha = 1 - confidence
    lo = 0.0 if wins == 0 else float(stats.beta.ppf(alpha / 2, wins, disc - wins + 1))
    hi = 1.0 if wins == disc else float(stats.beta.ppf(1 - alpha / 2, wins + 1, disc - wins))
    frac = disc / n_total
    return diff, scale * frac * (2 * lo - 1), scale * frac * (2 * hi - 1)


def _bootstrap_differences(samples: Sequence[PairedSample], *, resamples: int, rng: np.random.Generator,
                           hierarchical: bool) -> np.ndarray:
    """Bootstrap distribution of the pooled difference (ratio of sums per variant)."""
    scale = samples[0].scale
    seeds = len(samples)
    num_a = np.zeros(resamples)
    num_b = np.zeros(resamples)
    den_a = np.zeros(resamples)
    den_b = np.zeros(resamples)
    chosen = rng.integers(0, seeds, size=(resamples, seeds)) if hierarchical and seeds > 1 else \
        np.tile(np.arange(seeds), (resamples, 1))
    for slot in range(seeds):
        for s, sample in enumerate(samples):
            rows = np.nonzero(chosen[:, slot] == s)[0]
            if rows.size == 0:
                continue
            ad, bd = sample._dens()
            idx = rng.integers(0, sample.n, size=(rows.size, sample.n))
            num_a[rows] += sample.a[idx].sum(axis=1)
            num_b[rows] += sample.b[idx].sum(axis=1)
            den_a[rows] += ad[idx].sum(axis=1)
            den_b[rows] += bd[idx].sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return scale * (num_a / den_a - num_b / den_b)


def _pooled(samples: Sequence[PairedSample]) -> PairedSample:
    ad = [s._dens()[0] for s in samples]
    bd = [s._dens()[1] for s in samples]
    return PairedSample(np.concatenate([s.a for s in samples]), np.concatenate([s.b for s in samples]),
                        np.concatenate(ad), np.concatenate(bd), samples[0].scale)


def _means(sample: PairedSample) -> tuple[float, float]:
    ad, bd = sample._dens()
    return float(sample.scale * sample.a.sum() / ad.sum()), float(sample.scale * sample.b.sum() / bd.sum())


def _resolution_se(n: int, scale: float) -> float:
    return scale / n  # one discordant pair in n: the smallest step a paired difference can take


def paired_interval(samples: Sequence[PairedSample], *, binary: bool = False, confidence: float = CONFIDENCE,
                    resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> dict[str, Any]:
    """Difference, interval, smallest detectable difference and method for one metric over seeds.

    `samples`: one `PairedSample` per training seed. `binary`: values are 0/1 successes (one
    seed: exact McNemar interval). The bootstrap is seeded, so a report recomputes identically.
    """
    if not samples:
        raise ValueError("paired_interval: no samples")
    rng = np.random.default_rng(seed)
    pooled = _pooled(samples)
    diff = pooled.difference()
    n = pooled.n
    z = _z_sum(confidence)
    alpha = 1 - confidence
    if binary and len(samples) == 1:
        diff, low, high = exact_success_interval(pooled.a.astype(bool), pooled.b.astype(bool),
                                                 confidence=confidence, scale=pooled.scale)
        se = float(np.std(pooled.a - pooled.b, ddof=1) * pooled.scale / math.sqrt(n)) if n > 1 else math.nan
        method = "exact McNemar"
    else:
        boots = _bootstrap_differences(samples, resamples=resamples, rng=rng, hierarchical=len(samples) > 1)
        boots = boots[np.isfinite(boots)]
        if boots.size < resamples // 2:
            low = high = se = math.nan
        else:
            low, high = (float(v) for v in np.quantile(boots, [alpha / 2, 1 - alpha / 2]))
            se = float(boots.std(ddof=1))
        method = "hierarchical bootstrap (seeds, then trials)" if len(samples) > 1 else "paired bootstrap"
    if not math.isfinite(se) or se <= 0:
        se = _resolution_se(n, pooled.scale)
    return {"diff": diff, "low": low, "high": high, "mdd": z * se, "n_trials": n, "n_seeds": len(samples),
            "method": method}


def compare_paired(label: str, metric: str, samples: Sequence[PairedSample], *, claimed: str = "greater",
                   binary: bool = False, seed: int = 0, resamples: int = BOOTSTRAP_RESAMPLES) -> Comparison:
    """A `Comparison` over one or more seeds, with each seed's own difference and interval."""
    pooled = _pooled(samples)
    a, b = _means(pooled)
    overall = paired_interval(samples, binary=binary, seed=seed, resamples=resamples)
    per_seed = []
    if len(samples) > 1:
        for s in samples:
            one = paired_interval([s], binary=binary, seed=seed, resamples=resamples)
            ma, mb = _means(s)
            per_seed.append({"a": ma, "b": mb, **{k: one[k] for k in ("diff", "low", "high", "n_trials")}})
    return Comparison(label=label, metric=metric, a=a, b=b, claimed=claimed, per_seed=per_seed, **overall)


def compare_estimates(label: str, metric: str, a: tuple[float, float], b: tuple[float, float], *,
                      claimed: str = "greater", n: int = 0, confidence: float = CONFIDENCE) -> Comparison:
    """Two independent (mean, SE) estimates — for figures with no paired trials (e.g. MSTD, SFR).

    Normal interval of the difference with SE √(SEa² + SEb²).
    """
    diff = a[0] - b[0]
    se = math.hypot(a[1], b[1])
    zc = float(stats.norm.ppf(1 - (1 - confidence) / 2))
    if not (math.isfinite(diff) and math.isfinite(se)):
        low = high = math.nan
    else:
        low, high = diff - zc * se, diff + zc * se
    return Comparison(label=label, metric=metric, a=a[0], b=b[0], diff=diff, low=low, high=high,
                      mdd=_z_sum(confidence) * se if se > 0 else math.nan, n_trials=n, n_seeds=1,
                      method="normal (independent estimates)", claimed=claimed)


# ------------------------------------------------------------------ from trial records


def pair_records(a: Sequence[Any], b: Sequence[Any], *, where: str = "") -> tuple[list[Any], list[Any]]:
    """Match two variants' trial records by trial seed (the pairing key); error on unpaired trials."""
    def by_seed(records: Sequence[Any], name: str) -> dict[int, Any]:
        out: dict[int, Any] = {}
        for r in records:
            if r.seed is None:
                raise ValueError(f"{where}: a {name} trial record has no seed; paired comparison needs trial seeds")
            if r.seed in out:
                raise ValueError(f"{where}: {name} has two trials with seed {r.seed}")
            out[r.seed] = r
        return out

    ma, mb = by_seed(a, "A"), by_seed(b, "B")
    if set(ma) != set(mb):
        only_a, only_b = sorted(set(ma) - set(mb))[:5], sorted(set(mb) - set(ma))[:5]
        raise ValueError(f"{where}: trials are not paired: seeds only in A {only_a}, only in B {only_b}")
    keys = sorted(ma)
    return [ma[k] for k in keys], [mb[k] for k in keys]


def samples_from_records(metric: str, a: Sequence[Any], b: Sequence[Any], *, where: str = "") -> PairedSample:
    """A `PairedSample` of one metric from two variants' `TrialRecord`s of one training seed.

    Score: a pair where either trial has no score is left out (as `chi0.eval.summary` leaves
    unscored trials out of the average score); no scored pair at all is an error naming `where`.
    """
    ra, rb = pair_records(a, b, where=where)
    if metric == "success_rate":
        return PairedSample(np.array([r.success for r in ra], float), np.array([r.success for r in rb], float),
                            scale=100.0)
    if metric == "average_score":
        scored = [(x.score, y.score) for x, y in zip(ra, rb) if x.score is not None and y.score is not None]
        if not scored:
            raise ValueError(f"{where}: no paired trials with a score on both sides")
        return PairedSample(np.array([x for x, _ in scored], float), np.array([y for _, y in scored], float))
    if metric == "retry_cost":
        return PairedSample(np.array([r.retries for r in ra], float), np.array([r.retries for r in rb], float))
    if metric == "throughput":
        return PairedSample(np.array([r.success for r in ra], float), np.array([r.success for r in rb], float),
                            np.array([r.duration_s for r in ra], float), np.array([r.duration_s for r in rb], float),
                            scale=SECONDS_PER_HOUR)
    raise ValueError(f"metric: expected one of {PAIRED_METRICS}, got {metric!r}")


def compare_records(label: str, metric: str, a_by_seed: Sequence[Sequence[Any]], b_by_seed: Sequence[Sequence[Any]],
                    *, claimed: str | None = None, seed: int = 0) -> Comparison:
    """Compare two variants on `metric` from their trial records, one list per training seed."""
    if len(a_by_seed) != len(b_by_seed) or not a_by_seed:
        raise ValueError(f"{label}: {len(a_by_seed)} seed(s) of A but {len(b_by_seed)} of B")
    samples = [samples_from_records(metric, a, b, where=label) for a, b in zip(a_by_seed, b_by_seed)]
    if claimed is None:
        claimed = "greater" if HIGHER_IS_BETTER[metric] else "less"
    return compare_paired(label, metric, samples, claimed=claimed, binary=metric == "success_rate", seed=seed)


def compare_variants(records: Sequence[Any], a: str, b: str, *, task: str | None = None,
                     metrics: Sequence[str] = PAIRED_METRICS) -> list[Comparison]:
    """`a` vs `b` on every metric, from one pool of trial records (one training seed), paired by seed.

    The claimed direction is each metric's better direction (higher success/score/throughput,
    fewer retries)."""
    def pick(name: str) -> list[Any]:
        chosen = [r for r in records if r.variant == name and (task is None or r.task == task)]
        if not chosen:
            known = sorted({r.variant for r in records})
            raise ValueError(f"variant {name!r}: no trial records" + (f" for task {task!r}" if task else "")
                             + f"; variants present: {', '.join(known)}")
        return chosen

    ra, rb = pick(a), pick(b)
    return [compare_records(f"{a} vs {b}: {m}", m, [ra], [rb]) for m in metrics]
