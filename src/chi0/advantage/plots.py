"""Per-episode picture like the paper's Figure 4: cumulative value, green where positive, red where not."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from chi0.utils import atomic_write


def plot_episode(path: str | os.PathLike[str], cumulative: np.ndarray, indicator: np.ndarray, *,
                 gt_progress: np.ndarray | None = None, stage_index: np.ndarray | None = None,
                 title: str = "") -> Path:
    """Write a PNG of the cumulative value coloured by the indicator (green positive, red negative)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    c = np.asarray(cumulative, dtype=np.float64)
    ind = np.asarray(indicator, dtype=bool)
    t = np.arange(c.size)
    fig, ax = plt.subplots(figsize=(7, 3), dpi=100)
    if c.size > 1:
        segments = np.stack([np.stack([t[:-1], c[:-1]], 1), np.stack([t[1:], c[1:]], 1)], 1)
        colors = np.where(ind[:-1, None], [[0.1, 0.6, 0.2, 1.0]], [[0.85, 0.15, 0.15, 1.0]])
        ax.add_collection(LineCollection(segments, colors=colors, linewidths=2))
    if gt_progress is not None:
        ax.plot(t, gt_progress, "k--", lw=1, label="ground-truth progress")
        ax.legend(loc="upper left", fontsize=8)
    if stage_index is not None:
        for b in np.flatnonzero(np.diff(np.asarray(stage_index))) + 1:
            ax.axvline(b, color="0.6", lw=0.8, ls=":")
    lo = min(c.min(initial=0.0), 0.0 if gt_progress is None else float(np.min(gt_progress)))
    hi = max(c.max(initial=1.0), 1.0 if gt_progress is None else float(np.max(gt_progress)))
    ax.set_xlim(0, max(c.size - 1, 1))
    ax.set_ylim(lo - 0.05, hi + 0.05)
    ax.set_xlabel("frame")
    ax.set_ylabel("cumulative value")
    ax.set_title(title or "cumulative value (green: positive, red: negative)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png")
    plt.close(fig)
    return path
