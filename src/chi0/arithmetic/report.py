"""The plot that goes with `merge_report.json`: α per candidate and losses, per strategy."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from chi0.utils.figures import save_png


def plot_report(path: str | os.PathLike[str], candidates: Sequence[Mapping[str, Any]],
                strategies: Sequence[Mapping[str, Any]], *, baselines: Mapping[str, float | None] | None = None,
                title: str = "Model Arithmetic") -> Path:
    """PNG with two panels: α of every candidate under each strategy (grouped bars), and the
    validation loss of every candidate, baseline and merge (lower is better)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [str(c.get("name", i)) for i, c in enumerate(candidates)]
    n, s = len(names), max(len(strategies), 1)
    fig, (ax_a, ax_l) = plt.subplots(1, 2, figsize=(max(8, 1.6 * n + 6), 4.2))
    width = 0.8 / s
    for j, st in enumerate(strategies):
        xs = [i - 0.4 + width * (j + 0.5) for i in range(n)]
        ax_a.bar(xs, st["alpha"], width=width, label=st["strategy"])
    ax_a.set_xticks(range(n), names, rotation=30, ha="right", fontsize=8)
    ax_a.set_ylabel("α")
    ax_a.set_ylim(0, 1.05)
    ax_a.set_title("mixing weights")
    if strategies:
        ax_a.legend(fontsize=7)
    labels, values, colors = [], [], []
    for c, name in zip(candidates, names):
        if c.get("loss") is not None:
            labels.append(name)
            values.append(c["loss"])
            colors.append("tab:gray")
    for key, val in (baselines or {}).items():
        if val is not None:
            labels.append(key)
            values.append(val)
            colors.append("tab:orange")
    for st in strategies:
        if st.get("merged_loss") is not None:
            labels.append(st["strategy"])
            values.append(st["merged_loss"])
            colors.append("tab:blue")
    if values:
        ax_l.bar(range(len(values)), values, color=colors)
        ax_l.set_xticks(range(len(values)), labels, rotation=30, ha="right", fontsize=8)
        ax_l.set_ylabel("validation loss")
        lo = min(values)
        ax_l.set_ylim(max(0.0, lo - 0.2 * (max(values) - lo) - 1e-12), max(values) * 1.02 + 1e-12)
    else:
        ax_l.text(0.5, 0.5, "no validation data", ha="center", va="center", transform=ax_l.transAxes)
    ax_l.set_title("validation loss — gray: candidates, orange: baselines, blue: merges", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)


def plot_workflow(path: str | os.PathLike[str], evaluations: Mapping[str, Mapping[str, Any]]) -> Path:
    """PNG: validation loss of every model (single best, full data, each merge), one panel per
    validation set (in-domain, OOD)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(evaluations)
    fig, axes = plt.subplots(1, max(len(names), 1), figsize=(6 * max(len(names), 1), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names):
        models = evaluations[name]["models"]
        labels = [m for m in models if models[m].get("loss") is not None]
        values = [models[m]["loss"] for m in labels]
        colors = ["tab:orange" if m in ("single_best", "full_data") else "tab:blue" for m in labels]
        ax.bar(range(len(values)), values, color=colors)
        ax.set_xticks(range(len(values)), labels, rotation=30, ha="right", fontsize=8)
        if values:
            lo, hi = min(values), max(values)
            ax.set_ylim(max(0.0, lo - 0.2 * (hi - lo) - 1e-12), hi * 1.02 + 1e-12)
        ax.set_title(f"{name} validation loss (orange: baselines)", fontsize=9)
    fig.suptitle("Model Arithmetic: merges vs single best vs full data")
    fig.tight_layout()
    return save_png(fig, path)
