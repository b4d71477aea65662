"""Evaluate estimators on held-out episodes and compare the three variants under one budget.

`evaluate_estimator` labels held-out episodes with one estimator and measures stability
(MSTD, SFR) and fidelity (against ground-truth progress); `compare_estimators` trains
`stage`, `direct` and `value` with the same budget for several seeds and writes the
comparison table (markdown + JSON) and per-episode plots. The ground-truth advantage is
measured too (row `ground_truth`): the smoothness a perfect estimator would show.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from chi0.advantage.labeling import compute_advantages, progress_advantage, top_fraction_indicator
from chi0.advantage.metrics import DEFAULT_SFR_DELTA, cumulative_value, signal_metrics
from chi0.advantage.model import VARIANTS, AdvantageEstimator, load_estimator
from chi0.advantage.plots import plot_episode
from chi0.advantage.table import EpisodeTable, load_table
from chi0.advantage.training import AdvantageTrainConfig, train_estimator
from chi0.data import open_dataset
from chi0.utils import atomic_write_text, get_logger, summary_line, write_result
from chi0.utils.markdown import markdown_table
from chi0.utils.stats import mean_and_se

log = get_logger(__name__)

TABLE_METRICS = (
    ("mstd", "MSTD ↓"),
    ("sfr", "SFR ↑"),
    ("mstd_over_variance", "MSTD/Var ↓"),
    ("mstd_interior", "MSTD interior ↓"),
    ("sfr_interior", "SFR interior ↑"),
    ("progress_spearman", "progress ρ ↑"),
    ("advantage_spearman", "advantage ρ ↑"),
    ("indicator_agreement", "indicator agreement ↑"),
    ("indicator_flip_rate", "indicator flips ↓"),
)


def ground_truth_labels(table: EpisodeTable, *, interval: int, top: float, per_stage: bool,
                        target_scale: float = 1.0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The ground-truth advantage scale·(P[t+Δ] − P[t]) and its top-ε indicator, per episode."""
    adv = [progress_advantage(p, interval, target_scale) for p in table.progress]
    flags = top_fraction_indicator(adv, top, groups=table.stage_index if per_stage else None)
    return adv, flags


def _resolve_table(data: EpisodeTable | str | os.PathLike[str], model: AdvantageEstimator,
                   episodes: Sequence[int] | None) -> EpisodeTable:
    if isinstance(data, EpisodeTable):
        return data if episodes is None else data.subset(list(episodes))
    cfg = model.config
    return load_table(data, episodes=episodes, state_keys=cfg.state_keys, camera_keys=cfg.camera_keys,
                      image_size=cfg.image_size if cfg.camera_keys else None, progress_key=cfg.progress_key,
                      num_stages=cfg.num_stages)


def evaluate_estimator(estimator: AdvantageEstimator | str | os.PathLike[str],
                       data: EpisodeTable | str | os.PathLike[str], *, episodes: Sequence[int] | None = None,
                       interval: int = 50, top: float = 0.3, per_stage: bool = False,
                       delta: float = DEFAULT_SFR_DELTA, plot_dir: str | os.PathLike[str] | None = None,
                       max_plots: int = 3, name: str | None = None) -> dict[str, Any]:
    """Stability and fidelity of one estimator on held-out episodes (a table or a dataset root)."""
    model = estimator if isinstance(estimator, AdvantageEstimator) else load_estimator(estimator)
    table = _resolve_table(data, model, episodes)
    if per_stage and table.stage_index is None:
        raise KeyError("--per-stage needs a 'stage_index' column in the held-out data")
    scale = model.config.target_scale
    t0 = time.perf_counter()
    adv = compute_advantages(model, table, interval=interval, show_progress=False)
    wall = time.perf_counter() - t0
    flags = top_fraction_indicator(adv, top, groups=table.stage_index if per_stage else None)
    gt_adv, gt_flags = ground_truth_labels(table, interval=interval, top=top, per_stage=per_stage,
                                           target_scale=scale)
    figures = signal_metrics(adv, flags, table.progress, gt_adv, gt_flags, interval=interval,
                             target_scale=scale, delta=delta)
    frames = int(sum(table.lengths))
    figures.update({"variant": model.variant, "episodes": table.episode_index, "frames": frames,
                    "interval": interval, "top": top, "per_stage": per_stage,
                    "frames_per_s": frames / wall if wall > 0 else float("inf")})
    if plot_dir is not None:
        label = name or model.variant
        plots = []
        for row in range(min(max_plots, table.num_episodes)):
            ep = table.episode_index[row]
            plots.append(str(plot_episode_row(Path(plot_dir) / f"{label}_episode{ep:04d}.png", adv[row], flags[row],
                                              table, row, interval, scale, title=f"{label}: episode {ep}")))
        figures["plots"] = plots
    return figures


def plot_episode_row(path: Path, adv: np.ndarray, flags: np.ndarray, table: EpisodeTable, row: int,
                     interval: int, scale: float, title: str) -> Path:
    return plot_episode(path, cumulative_value(adv, interval, scale), flags, gt_progress=table.progress[row],
                        stage_index=None if table.stage_index is None else table.stage_index[row], title=title)


def ground_truth_metrics(table: EpisodeTable, *, interval: int, top: float, per_stage: bool,
                         delta: float) -> dict[str, Any]:
    """The figures of the ground-truth advantage itself (what a perfect estimator would score)."""
    adv, flags = ground_truth_labels(table, interval=interval, top=top, per_stage=per_stage)
    return signal_metrics(adv, flags, table.progress, adv, flags, interval=interval, delta=delta)




def comparison_markdown(rows: dict[str, dict[str, Any]], *, title: str = "") -> str:
    """A markdown table: one row per variant, mean ± standard error over seeds per metric."""
    def cell(m: float, s: float | None) -> str:  # the ground truth (SE 0) has no ±; one seed's SE is n/a
        if not np.isfinite(m):
            return "n/a"
        if s == 0.0:
            return f"{m:.4g}"
        return f"{m:.4g} ± {s:.2g}" if s is not None and np.isfinite(s) else f"{m:.4g} ± n/a"

    lines = [f"### {title}", ""] if title else []
    lines += markdown_table(["variant", "seeds", *(label for _, label in TABLE_METRICS)],
                            ([name, row["seeds"], *(cell(row[k]["mean"], row[k]["se"]) for k, _ in TABLE_METRICS)]
                             for name, row in rows.items()))
    return "\n".join(lines) + "\n"


def _num_episodes(root: str | os.PathLike[str]) -> int:
    return open_dataset(root).num_episodes


def evaluate_many(data: str | os.PathLike[str] | EpisodeTable, estimators: Sequence[str | os.PathLike[str]],
                  out_dir: str | os.PathLike[str], *, episodes: Sequence[int] | None = None, interval: int = 50,
                  top: float = 0.3, per_stage: bool = False, delta: float = DEFAULT_SFR_DELTA,
                  max_plots: int = 3, group: bool = False) -> dict[str, Any]:
    """Evaluate several estimator folders on the same held-out episodes; write evaluation.json/.md and plots.

    With `group`, estimators of the same variant (e.g. one per seed) share one row: mean ± se.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, Any]] = {}
    runs: dict[str, dict[str, Any]] = {}
    table: EpisodeTable | None = data if isinstance(data, EpisodeTable) else None
    plotted: set[str] = set()
    for path in estimators:
        model = load_estimator(path)
        name = f"{model.variant} ({Path(path).name})"
        if table is None:
            table = _resolve_table(data, model, episodes)
            episodes = None
        figures = evaluate_estimator(model, table, interval=interval, top=top, per_stage=per_stage, delta=delta,
                                     plot_dir=out / "plots", name=f"{model.variant}_{Path(path).name}",
                                     max_plots=0 if group and model.variant in plotted else max_plots)
        plotted.add(model.variant)
        figures["estimator"] = str(path)
        runs[name] = figures
    assert table is not None
    groups: dict[str, list[dict[str, Any]]] = {}
    for name, figures in runs.items():
        groups.setdefault(figures["variant"] if group else name, []).append(figures)
    for name, rs in groups.items():
        rows[name] = {"seeds": len(rs)}
        for k, _ in TABLE_METRICS:
            m, se = mean_and_se([r[k] for r in rs])
            rows[name][k] = {"mean": m, "se": se, "values": [r[k] for r in rs]}
    gt = ground_truth_metrics(table, interval=interval, top=top, per_stage=per_stage, delta=delta)
    rows["ground_truth"] = {"seeds": 0, **{k: {"mean": gt[k], "se": 0.0} for k, _ in TABLE_METRICS}}
    title = (f"{table.num_episodes} held-out episodes, interval {interval}, top {top}"
             f"{' per stage' if per_stage else ''}, SFR δ={delta}")
    result = {"rows": rows, "runs": runs, "episodes": table.episode_index, "interval": interval, "top": top,
              "per_stage": per_stage, "sfr_delta": delta}
    write_result(out / "evaluation.json", "advantage.evaluate", result)
    atomic_write_text(out / "evaluation.md", comparison_markdown(rows, title=title))
    return result


def compare_estimators(train_data: EpisodeTable | str | os.PathLike[str],
                       heldout: EpisodeTable | str | os.PathLike[str] | None = None, *,
                       out_dir: str | os.PathLike[str], variants: Sequence[str] = VARIANTS,
                       seeds: Sequence[int] = (0, 1, 2), config: AdvantageTrainConfig | None = None,
                       train_episodes: Sequence[int] | None = None, heldout_episodes: Sequence[int] | None = None,
                       interval: int = 50, top: float = 0.3, per_stage: bool = False,
                       delta: float = DEFAULT_SFR_DELTA, max_plots: int = 3) -> dict[str, Any]:
    """Train every variant for every seed with the same budget, evaluate on held-out episodes, tabulate.

    `heldout` defaults to `train_data` with `heldout_episodes` (which must then be given).
    Writes `out_dir/<variant>/seed<k>/` (estimators), `comparison.json`, `comparison.md`
    and `plots/`. Returns the comparison dict (per-variant mean ± se and every run).
    """
    base = config or AdvantageTrainConfig()
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r}; choose from {VARIANTS}")
    if heldout is None:
        if heldout_episodes is None:
            raise ValueError("compare_estimators: give held-out data or heldout_episodes")
        heldout = train_data
        if train_episodes is None:  # never train on the held-out episodes
            total = train_data.num_episodes if isinstance(train_data, EpisodeTable) else _num_episodes(train_data)
            train_episodes = [e for e in range(total) if e not in set(heldout_episodes)]
        overlap = sorted(set(train_episodes) & set(heldout_episodes))
        if overlap:
            raise ValueError(f"compare_estimators: episodes {overlap[:10]} are both training and held-out")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    runs: dict[str, list[dict[str, Any]]] = {}
    heldout_table: EpisodeTable | None = None
    for variant in variants:
        for seed in seeds:
            cfg = replace(base, variant=variant, seed=int(seed))
            model, train_result = train_estimator(train_data, out / variant / f"seed{seed}", cfg,
                                                  episodes=list(train_episodes) if train_episodes else None)
            if heldout_table is None:
                heldout_table = _resolve_table(heldout, model, heldout_episodes)
            figures = evaluate_estimator(model, heldout_table, interval=interval, top=top, per_stage=per_stage,
                                         delta=delta, plot_dir=out / "plots" if seed == seeds[0] else None,
                                         max_plots=max_plots)
            figures["seed"] = int(seed)
            figures["train_final_loss"] = train_result.get("final_loss")
            figures["train_wall_s"] = train_result.get("train_wall_s")
            runs.setdefault(variant, []).append(figures)
            log.info(summary_line(f"advantage.compare[{variant} seed {seed}]", mstd=figures["mstd"],
                                  sfr=figures["sfr"], progress_rho=figures["progress_spearman"]))
    assert heldout_table is not None
    rows: dict[str, dict[str, Any]] = {}
    for variant, rs in runs.items():
        row: dict[str, Any] = {"seeds": len(rs)}
        for key, _ in TABLE_METRICS:
            m, s = mean_and_se([r[key] for r in rs])
            row[key] = {"mean": m, "se": s, "values": [r[key] for r in rs]}
        rows[variant] = row
    gt = ground_truth_metrics(heldout_table, interval=interval, top=top, per_stage=per_stage, delta=delta)
    rows["ground_truth"] = {"seeds": 0, **{k: {"mean": gt[k], "se": 0.0, "values": [gt[k]]}
                                           for k, _ in TABLE_METRICS}}
    budget = {k: v for k, v in asdict(base).items() if k not in ("variant", "seed")}
    title = (f"Stage Advantage variants on {heldout_table.num_episodes} held-out episodes, interval {interval}, "
             f"top {top}{' per stage' if per_stage else ''}, SFR δ={delta}, {len(seeds)} seeds")
    md = comparison_markdown(rows, title=title)
    result = {"rows": rows, "runs": runs, "budget": budget, "seeds": list(seeds), "interval": interval, "top": top,
              "per_stage": per_stage, "sfr_delta": delta, "heldout_episodes": heldout_table.episode_index,
              "heldout_frames": int(sum(heldout_table.lengths)), "wall_s": time.perf_counter() - t0}
    write_result(out / "comparison.json", "advantage.compare", result)
    atomic_write_text(out / "comparison.md", md)
    log.info(summary_line("advantage.compare", variants=len(variants), seeds=len(seeds),
                          wall_s=result["wall_s"]))
    return result
