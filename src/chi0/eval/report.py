"""Evaluation report: the four metrics per (task, variant) as a table (markdown + JSON) and bar charts.

One chart per task with one panel per metric and one bar per variant, with standard-error
bars, like the paper's ablation figures. Variants appear in the order given, else in the
order they first appear in the records, so the file order controls the figure.
"""

from __future__ import annotations

import io
import math
import os
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from chi0.eval.metrics import HIGHER_IS_BETTER, METRIC_LABELS, METRICS, Estimate
from chi0.eval.records import TrialRecord, read_many
from chi0.eval.rubrics import RubricSet
from chi0.eval.summary import TrialSummary, summarise_trials
from chi0.utils import atomic_write_bytes, atomic_write_text, summary_line, write_result
from chi0.utils.markdown import markdown_table

SE_METHOD = {
    "success_rate": "percent; SE = sample std (ddof=1) of per-trial 0/100 outcomes / sqrt(n) "
                    "= 100*sqrt(p(1-p)/(n-1))",
    "throughput": "3600 * sum(success) / sum(duration_s); delta-method SE of a ratio of means: "
                  "3600 * std(x - R*y, ddof=1) / (mean(y) * sqrt(n)), R = mean(x)/mean(y)",
    "retry_cost": "mean retries per trial; SE = std(ddof=1)/sqrt(n)",
    "average_score": "mean rubric score (0-100) per trial; SE = std(ddof=1)/sqrt(n)",
    "duration": "mean seconds per trial (success or not); SE = std(ddof=1)/sqrt(n)",
}


@dataclass(frozen=True)
class GroupSummary(TrialSummary):
    """Metrics of one variant on one task: its trials' `TrialSummary` (the one summariser's fields,
    inherited rather than listed again) and how they ended."""

    task: str = field(kw_only=True)
    variant: str = field(kw_only=True)
    end_reasons: dict[str, int] = field(default_factory=dict, kw_only=True)  # records that say how they ended

    def metric(self, name: str) -> Estimate | None:
        return getattr(self, name)

    def to_dict(self) -> dict[str, Any]:
        return {"task": self.task, "variant": self.variant, "n": self.n, "successes": self.successes,
                "operating_hours": self.operating_hours, **self.metrics(), "score_source": self.score_source,
                "end_reasons": dict(self.end_reasons)}


@dataclass
class Report:
    groups: list[GroupSummary]
    tasks: list[str]
    variants: dict[str, list[str]]  # task -> variants in display order
    sources: list[str] = field(default_factory=list)

    def group(self, task: str, variant: str) -> GroupSummary:
        for g in self.groups:
            if g.task == task and g.variant == variant:
                return g
        raise KeyError(f"no trials for task {task!r}, variant {variant!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"records": self.sources, "tasks": self.tasks, "variants": self.variants,
                "groups": [g.to_dict() for g in self.groups], "se_method": SE_METHOD}


def summarise(items: Sequence[tuple[str, TrialRecord]], rubrics: RubricSet | None = None, *,
              variants: Sequence[str] | None = None, sources: Sequence[str] = ()) -> Report:
    """The metrics of every (task, variant) group of records paired with their origins, each group
    summarised by `chi0.eval.summary.summarise_trials` with its task's rubric (if it has one)."""
    if not items:
        raise ValueError("no trial records to report on")
    rubrics = rubrics or RubricSet()
    present: dict[str, list[str]] = {}
    for _, rec in items:
        present.setdefault(rec.task, [])
        if rec.variant not in present[rec.task]:
            present[rec.task].append(rec.variant)
    if variants is not None:
        every = {v for vs in present.values() for v in vs}
        unknown = [v for v in variants if v not in every]
        if unknown:
            raise ValueError(f"unknown variant(s) {unknown}; the records hold {sorted(every)}")
        present = {t: [v for v in variants if v in vs] for t, vs in present.items()}
        present = {t: vs for t, vs in present.items() if vs}
    groups = []
    for task, task_variants in present.items():
        for variant in task_variants:
            sel = [(o, r) for o, r in items if r.task == task and r.variant == variant]
            s = summarise_trials(sel, rubric=rubrics.get(task), label=f"task {task!r}, variant {variant!r}")
            ended = dict(Counter(r.end_reason for _, r in sel if r.end_reason is not None))
            groups.append(GroupSummary(task=task, variant=variant, **{f.name: getattr(s, f.name) for f in fields(s)},
                                       end_reasons=ended))
    return Report(groups=groups, tasks=list(present), variants=present, sources=list(sources))


def _fmt(est: Estimate | None, digits: int) -> str:
    return "—" if est is None else est.format(digits)


DIGITS = {"success_rate": 1, "throughput": 2, "retry_cost": 2, "average_score": 1, "duration": 1}


def to_markdown(report: Report, figures: dict[str, str] | None = None) -> str:
    """The report as markdown: one table per task, metric definitions, figure links."""
    lines = ["# Evaluation report", ""]
    if report.sources:
        lines += ["Records: " + ", ".join(f"`{s}`" for s in report.sources), ""]
    lines += ["Each cell is mean ± standard error over the trials of that variant.", ""]
    for task in report.tasks:
        lines += [f"## {task}", ""]
        header = ["Variant", "Trials", "Successes", *[METRIC_LABELS[m] for m in METRICS], "Score from"]
        groups = [report.group(task, variant) for variant in report.variants[task]]
        lines += markdown_table(header, ([g.variant, g.n, g.successes, *[_fmt(g.metric(m), DIGITS[m]) for m in METRICS],
                                          g.score_source] for g in groups),
                                align=["left", "right", "right", *["right"] * len(METRICS), "left"])
        lines.append("")
        ended = [g for g in groups if set(g.end_reasons) - {"success"}]
        if ended:  # simulated trials say how they ended; early ends (docs/eval.md) show here
            lines += ["How the trials ended: " + "; ".join(
                f"{g.variant}: " + ", ".join(f"{n} {why}" for why, n in sorted(g.end_reasons.items(),
                                                                           key=lambda kv: -kv[1]))
                for g in ended), ""]
        if figures and task in figures:
            lines += [f"![{task}]({figures[task]})", ""]
    lines += ["## Metric definitions", ""]
    lines += [f"- **{METRIC_LABELS[m]}**: {SE_METHOD[m]}." for m in METRICS]
    lines += ["- With fewer than two trials the standard error is undefined (n/a).", ""]
    return "\n".join(lines)


def _safe_name(task: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", task).strip("_") or "task"


def plot_task(report: Report, task: str, path: str | os.PathLike[str]) -> Path:
    """Bar chart of the four metrics for every variant of `task`, error bars = SE; written atomically."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    variants = report.variants[task]
    colors = plt.get_cmap("tab10").colors
    every = list(dict.fromkeys(v for vs in report.variants.values() for v in vs))  # same colour per variant
    fig, axes = plt.subplots(1, len(METRICS), figsize=(3.2 * len(METRICS), 3.4), constrained_layout=True)
    for ax, metric in zip(axes, METRICS):
        means, errs = [], []
        for v in variants:
            est = report.group(task, v).metric(metric)
            means.append(math.nan if est is None else est.mean)
            errs.append(0.0 if est is None or not math.isfinite(est.se) else est.se)
        xs = range(len(variants))
        ax.bar(xs, [0.0 if math.isnan(m) else m for m in means], yerr=errs, capsize=3,
               color=[colors[every.index(v) % len(colors)] for v in variants], edgecolor="black", linewidth=0.5)
        ax.set_xticks(list(xs), variants, rotation=30, ha="right", fontsize=8)
        arrow = "↑" if HIGHER_IS_BETTER[metric] else "↓"
        ax.set_title(f"{METRIC_LABELS[metric]} {arrow}", fontsize=9)
        if metric in ("success_rate", "average_score"):
            ax.set_ylim(0, 105)
        else:
            ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(task, fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_report(report: Report, out_dir: str | os.PathLike[str], *, plots: bool = True) -> dict[str, Any]:
    """Write `report.md`, `report.json` and one `<task>.png` per task into `out_dir`; return the JSON."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict[str, str] = {}
    if plots:
        for task in report.tasks:
            name = f"{_safe_name(task)}.png"
            plot_task(report, task, out / name)
            figures[task] = name
    atomic_write_text(out / "report.md", to_markdown(report, figures))
    result = {**report.to_dict(), "figures": figures, "summary": report_summary(report)}
    write_result(out / "report.json", "eval.report", result)
    return result


def report_summary(report: Report) -> str:
    best = max(report.groups, key=lambda g: g.success_rate.mean)
    return summary_line("eval report", tasks=len(report.tasks), groups=len(report.groups),
                        trials=sum(g.n for g in report.groups),
                        best=f"{best.task}/{best.variant} SR {best.success_rate.mean:.1f}%")


def report_from_files(paths: Iterable[str | os.PathLike[str]], out_dir: str | os.PathLike[str], *,
                      rubric_files: Iterable[str | os.PathLike[str]] = (),
                      variants: Sequence[str] | None = None, plots: bool = True) -> dict[str, Any]:
    """Read record files, summarise, write the report folder; the whole `chi0 eval report` job."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("no record files given")
    items = read_many(paths)
    rubrics = RubricSet.from_files(rubric_files)
    report = summarise(items, rubrics, variants=variants, sources=[str(p) for p in paths])
    return write_report(report, out_dir, plots=plots)
