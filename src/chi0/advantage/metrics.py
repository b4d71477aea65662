"""Stability and fidelity of a per-frame advantage signal.

Stability (the paper's figures), over consecutive frames t, t+1 of the same episode:
- MSTD = mean of (xₜ₊₁ − xₜ)² (lower is smoother);
- SFR  = share of pairs with |xₜ₊₁ − xₜ| ≤ δ, default δ = 0.01 (higher is smoother).
Both are pooled over all consecutive pairs of all episodes (pairs never span episodes).
`mstd_interior` / `sfr_interior` leave out each episode's last Δ frames, where the span
shrinks and the Δ/Δ' rescale amplifies noise.

A constant signal is perfectly "stable", so fidelity is always reported beside them:
- `progress_spearman`: Spearman correlation, per episode, of the cumulative value
  cₜ = (1/(Δ·scale))·Σ_{τ≤t} A_τ with ground-truth progress, averaged over episodes;
- `advantage_spearman`: Spearman correlation of A with the ground-truth advantage
  scale·(P[t+Δ] − P[t]) (same end rule), pooled over frames;
- `indicator_agreement`: share of frames whose indicator equals the one obtained by
  labelling the ground-truth advantage the same way (same ε, same grouping).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import spearmanr

DEFAULT_SFR_DELTA = 0.01


def _diffs(signals: Sequence[np.ndarray]) -> np.ndarray:
    parts = [np.diff(np.asarray(x, dtype=np.float64).reshape(-1)) for x in signals]
    return np.concatenate(parts) if parts else np.zeros(0)


def mstd(signals: Sequence[np.ndarray] | np.ndarray) -> float:
    """Mean squared temporal difference, pooled over consecutive frames of each episode."""
    if isinstance(signals, np.ndarray) and signals.ndim == 1:
        signals = [signals]
    d = _diffs(signals)
    return float(np.mean(d**2)) if d.size else float("nan")


def sfr(signals: Sequence[np.ndarray] | np.ndarray, delta: float = DEFAULT_SFR_DELTA) -> float:
    """Smooth frame ratio: share of consecutive-frame pairs with |xₜ₊₁ − xₜ| ≤ δ."""
    if delta < 0:
        raise ValueError(f"SFR delta must be >= 0, got {delta}")
    if isinstance(signals, np.ndarray) and signals.ndim == 1:
        signals = [signals]
    d = _diffs(signals)
    return float(np.mean(np.abs(d) <= delta + 1e-12)) if d.size else float("nan")


def cumulative_value(advantage: np.ndarray, interval: int, target_scale: float = 1.0) -> np.ndarray:
    """cₜ = Σ_{τ≤t} A_τ / (Δ·scale): the per-frame advantage integrated back to progress units."""
    a = np.asarray(advantage, dtype=np.float64)
    return np.cumsum(a) / (interval * target_scale)


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation; NaN when either side is constant or too short."""
    x, y = np.asarray(x, dtype=np.float64).reshape(-1), np.asarray(y, dtype=np.float64).reshape(-1)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(spearmanr(x, y).statistic)


def signal_metrics(advantage: Sequence[np.ndarray], indicator: Sequence[np.ndarray],
                   gt_progress: Sequence[np.ndarray], gt_advantage: Sequence[np.ndarray],
                   gt_indicator: Sequence[np.ndarray], *, interval: int, target_scale: float = 1.0,
                   delta: float = DEFAULT_SFR_DELTA) -> dict[str, Any]:
    """All figures for one signal; `advantage` is compared in global progress units (divided by scale)."""
    glob = [np.asarray(a, dtype=np.float64) / target_scale for a in advantage]
    per_ep = [spearman(cumulative_value(a, interval, target_scale), p) for a, p in zip(advantage, gt_progress)]
    finite = [v for v in per_ep if np.isfinite(v)]
    ind = np.concatenate(indicator)
    gti = np.concatenate(gt_indicator)
    flips = _diffs([np.asarray(i, dtype=np.float64) for i in indicator])
    var = float(np.var(np.concatenate(glob))) if glob else float("nan")
    m = mstd(glob)
    interior = [a[: a.size - interval] for a in glob if a.size > interval + 1]
    return {
        "mstd": m,
        "sfr": sfr(glob, delta),
        "mstd_interior": mstd(interior) if interior else float("nan"),
        "sfr_interior": sfr(interior, delta) if interior else float("nan"),
        "mstd_over_variance": m / var if var > 0 else float("nan"),
        "indicator_flip_rate": float(np.mean(np.abs(flips))) if flips.size else float("nan"),
        "progress_spearman": float(np.mean(finite)) if finite else float("nan"),
        "advantage_spearman": spearman(np.concatenate(advantage), np.concatenate(gt_advantage)),
        "indicator_agreement": float(np.mean(ind == gti)) if ind.size else float("nan"),
        "indicator_precision": float(np.mean(gti[ind])) if ind.any() else float("nan"),
        "sfr_delta": delta,
        "per_episode_progress_spearman": per_ep,
    }
