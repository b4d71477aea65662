"""Save a matplotlib figure atomically as PNG (headless: the Agg backend, never a display)."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

from chi0.utils.atomic import atomic_write_bytes


def pyplot() -> Any:
    """`matplotlib.pyplot` on the Agg backend, so plotting works on machines without a display."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_png(fig: Any, path: str | os.PathLike[str], *, dpi: int = 110) -> Path:
    """Render `fig` to PNG, write it atomically to `path`, and close the figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


TRIAL_METRICS = (("success_rate", "success rate (%)"), ("throughput", "throughput (tasks/h)"),
                 ("retry_cost", "retries / episode"), ("average_score", "score (/100)"))
"""The four trial figures every simulated comparison reports, with their axis titles."""
PERCENT_SCALE = {"success_rate": 100.0}
FULL_SCALE_AXES = ("success_rate", "average_score")


def metric_bars(rows: dict[str, dict[str, Any]], path: str | os.PathLike[str], *, title: str,
                colours: list[str] | None = None) -> Path:
    """One bar per row for each of `TRIAL_METRICS`, with standard-error bars.

    `rows[name][metric]` is `{"mean": …, "se": …}` (as `chi0.eval` summaries are)."""
    plt = pyplot()
    names = list(rows)
    fig, axes = plt.subplots(1, len(TRIAL_METRICS), figsize=(4 * len(TRIAL_METRICS), 3.6))
    for ax, (key, label) in zip(axes, TRIAL_METRICS):
        scale = PERCENT_SCALE.get(key, 1.0)  # success rates are fractions, drawn as %
        means = [scale * ((rows[n].get(key) or {}).get("mean") or 0.0) for n in names]
        errs = [scale * ((rows[n].get(key) or {}).get("se") or 0.0) for n in names]
        ax.bar(range(len(names)), means, yerr=errs, color=colours, capsize=3)
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
        ax.set_title(label, fontsize=10)
        if key in FULL_SCALE_AXES:  # 0-100 whatever the bars: all-zero bars must look like zero, not noise
            ax.set_ylim(0, 100)
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)
