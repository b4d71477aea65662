"""The Model Arithmetic pillar as one job: split → train candidates (+ full-data baseline) → merge → compare.

1. `chi0.data.split_dataset` partitions the episodes (seed 42 in the reference) into n disjoint
   subsets plus `val_episodes` held-out episodes (the in-domain validation set).
2. `chi0.train.train_policy` trains one candidate per subset, and a full-data baseline on the
   union of the subsets (the same episodes the candidates saw together).
3. For each validation set — in-domain (held-out episodes) and OOD (`ood_val`, e.g. DAgger or
   recovery data) — every strategy chooses α on that set and the merge is written
   (`run_merge`); the full-data baseline and the single best candidate are scored with the same
   evaluator (same batches, same noise and time), so every loss in the report is comparable.
4. Optionally (`sim_task`) every model (single best, full data, every merge) is evaluated by the
   `eval_fn(checkpoint, records_path) -> summary` the caller passes — simulated trials built by
   `chi0.recipe.parts.sim_eval_fn` for `chi0 merge workflow` and the recipe: success rate,
   throughput, retry cost and score. The pillar itself never imports evaluation.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chi0.arithmetic.api import MergeConfig, run_merge
from chi0.arithmetic.report import plot_workflow
from chi0.arithmetic.strategies import STRATEGIES
from chi0.arithmetic.validation import chi0_evaluator, load_candidate_state
from chi0.data import merge_datasets, split_dataset
from chi0.train import TrainConfig, train_policy
from chi0.utils import get_logger, read_json, summary_line, write_result

log = get_logger(__name__)

DEFAULT_STRATEGIES = [s for s in STRATEGIES if s != "manual"]
REPORT_NAME = "model_arithmetic_report.json"
PLOT_NAME = "model_arithmetic_report.png"


@dataclass(frozen=True)
class WorkflowConfig:
    """Options of `run_model_arithmetic`; `train_overrides` are `TrainConfig` fields (JSON-style)."""

    n_subsets: int = 4
    seed: int = 42
    val_episodes: int = 2
    strategies: list[str] = field(default_factory=lambda: list(DEFAULT_STRATEGIES))
    train_overrides: dict[str, Any] = field(default_factory=dict)
    full_baseline: bool = True
    batch_size: int = 32
    num_batches: int = 8
    val_seed: int = 0
    gd_iterations: int = 50
    sim_task: str | None = None
    sim_episodes: int = 10
    sim_buffer: str = "smoothing"
    sim_latency: int = 0
    sim_seed: int = 1000
    sim_max_steps: int | None = None  # None: the task's own episode limit
    overwrite: bool = False


def _train_config(overrides: dict[str, Any], val_dir: Path | None) -> Any:
    base = TrainConfig().to_json()
    # The candidates' own validation loss is on the held-out episodes, not on a slice of their subset.
    if val_dir is not None:
        base.update(val_fraction=0.0, val_dataset=str(val_dir))
    policy = {**base.pop("policy"), **overrides.get("policy", {})}
    merged = {**base, **{k: v for k, v in overrides.items() if k != "policy"}, "policy": policy}
    return TrainConfig.from_json(merged)


def _train(dataset: Path, out: Path, cfg: Any) -> Path:
    if (out / "config.json").is_file() and (out / "model.safetensors").is_file():
        log.info("reusing trained checkpoint %s", out)
        return out
    result = train_policy(dataset, out, cfg)
    return Path(result.checkpoint)


@dataclass(frozen=True)
class TrainingPlan:
    """What `run_model_arithmetic` trains: `jobs` of `(dataset, out, TrainConfig)`, one per subset and then the
    full-data model, over the `split` (its subset folders and in-domain validation folder)."""

    jobs: list[tuple[Path, Path, Any]]
    subset_dirs: list[Path]
    val_dir: Path | None
    split: dict[str, Any]
    train_config: Any


def training_jobs(dataset_root: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                  config: WorkflowConfig | None = None) -> TrainingPlan:
    """The trainings `run_model_arithmetic` needs; splits the dataset on first use. A caller may train
    `plan.jobs` beside others first (one parallel batch), and `run_model_arithmetic` then reuses them."""
    cfg = config or WorkflowConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    split_dir = out / "split"
    if (split_dir / "split.json").is_file() and not cfg.overwrite:
        split = read_json(split_dir / "split.json")
    else:
        split = split_dataset(dataset_root, cfg.n_subsets, cfg.seed, split_dir, val_episodes=cfg.val_episodes,
                              overwrite=cfg.overwrite)
    subset_dirs = [split_dir / d for d in split["subset_dirs"]]
    val_dir = split_dir / split["val_dir"] if split.get("val_dir") else None
    train_cfg = _train_config(cfg.train_overrides, val_dir)
    jobs = [(d, out / "candidates" / f"candidate_{i}", train_cfg) for i, d in enumerate(subset_dirs)]
    if cfg.full_baseline:
        union = out / "full_data"
        if not (union / "meta" / "info.json").is_file():
            merge_datasets(subset_dirs, union, overwrite=True)
        jobs.append((union, out / "full_baseline", train_cfg))
    return TrainingPlan(jobs, subset_dirs, val_dir, split, train_cfg)


def run_model_arithmetic(dataset_root: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                         config: WorkflowConfig | None = None, *,
                         ood_val: str | os.PathLike[str] | None = None,
                         train_many: Callable[[list[tuple[Path, Path, Any]]], list[Path]] | None = None,
                         eval_fn: Callable[[Path, Path], dict[str, Any]] | None = None) -> dict[str, Any]:
    """Run the whole pillar on `dataset_root` into `out_dir`; returns the report (also written to
    `out_dir/model_arithmetic_report.json`). Finished training runs are reused on a rerun.

    `train_many(jobs)` trains `(dataset, out, TrainConfig)` jobs and returns their checkpoints
    (e.g. in parallel processes); by default they are trained one after another here.
    `eval_fn(checkpoint, records_path)` evaluates one model (needed when `config.sim_task` is set)."""
    cfg = config or WorkflowConfig()
    if cfg.sim_task and eval_fn is None:
        raise ValueError("model arithmetic: sim_task needs an eval_fn (chi0.recipe.parts.sim_eval_fn builds one)")
    t0 = time.perf_counter()
    out = Path(out_dir)
    plan = training_jobs(dataset_root, out, cfg)
    split, subset_dirs, val_dir, train_cfg = plan.split, plan.subset_dirs, plan.val_dir, plan.train_config
    trained = train_many(plan.jobs) if train_many is not None else [_train(*job) for job in plan.jobs]
    candidates = trained[:len(subset_dirs)]
    full = trained[len(subset_dirs)] if cfg.full_baseline else None

    vals: dict[str, Path] = {}
    if val_dir is not None:
        vals["in_domain"] = val_dir
    if ood_val is not None:
        vals["ood"] = Path(ood_val)
    if not vals:
        raise ValueError("model arithmetic: no validation set (val_episodes=0 and no ood_val)")

    evaluations: dict[str, Any] = {}
    for name, vroot in vals.items():
        ev = chi0_evaluator(candidates[0], vroot, batch_size=cfg.batch_size, num_batches=cfg.num_batches,
                            seed=cfg.val_seed)
        mcfg = MergeConfig(strategies=list(cfg.strategies), batch_size=cfg.batch_size, num_batches=cfg.num_batches,
                           seed=cfg.val_seed, gd_iterations=cfg.gd_iterations, overwrite=True)
        report = run_merge(candidates, out / "merges" / name, mcfg, evaluator=ev, val_label=str(vroot))
        cand_losses = [c["loss"] for c in report["candidates"]]
        best_i = int(np.argmin(cand_losses))
        rows: dict[str, Any] = {"single_best": {"loss": cand_losses[best_i], "checkpoint": str(candidates[best_i])}}
        if full is not None:
            rows["full_data"] = {"loss": ev.loss(load_candidate_state(full)), "checkpoint": str(full)}
        for st in report["strategies"]:
            rows[st["strategy"]] = {"loss": st["merged_loss"], "alpha": st["alpha"], "checkpoint": st["out"]}
        evaluations[name] = {"dataset": str(vroot), "candidate_losses": cand_losses, "models": rows,
                             "merge_report": str(out / "merges" / name / "merge_report.json")}
        # every merge scored on the other validation sets too (cross-domain comparison)
        for other, oroot in vals.items():
            if other == name:
                continue
            ev_o = chi0_evaluator(candidates[0], oroot, batch_size=cfg.batch_size, num_batches=cfg.num_batches,
                                  seed=cfg.val_seed)
            for row in rows.values():
                row[f"loss_on_{other}"] = ev_o.loss(load_candidate_state(row["checkpoint"]))

    sim: dict[str, Any] = {}
    if cfg.sim_task:
        sim_dir = out / "sim"
        sim_dir.mkdir(parents=True, exist_ok=True)
        seen: dict[str, Any] = {}
        for vname, ev_rec in evaluations.items():
            for model, row in ev_rec["models"].items():
                ck = row["checkpoint"]
                if ck not in seen:
                    where = sim_dir / vname if model not in ("single_best", "full_data") else sim_dir
                    where.mkdir(parents=True, exist_ok=True)
                    seen[ck] = eval_fn(Path(ck), where / f"{Path(ck).name}.jsonl") if Path(ck).exists() else None
                sim[f"{vname}/{model}"] = seen[ck]
    report = {
        "dataset": str(dataset_root),
        "split": split,
        "candidates": [str(c) for c in candidates],
        "full_baseline": None if full is None else str(full),
        "train_config": train_cfg.to_json(),
        "validation": evaluations,
        "sim": sim or None,
        "config": asdict(cfg),
        "seconds": time.perf_counter() - t0,
    }
    report["plot"] = str(plot_workflow(out / PLOT_NAME, evaluations))
    write_result(out / REPORT_NAME, "model_arithmetic", report)
    figures: dict[str, Any] = {"candidates": len(candidates)}
    for vname, ev_rec in evaluations.items():
        models = ev_rec["models"]
        figures[f"{vname}_single_best"] = models["single_best"]["loss"]
        if "full_data" in models:
            figures[f"{vname}_full_data"] = models["full_data"]["loss"]
        merged = {k: v["loss"] for k, v in models.items() if k not in ("single_best", "full_data") and v["loss"]}
        if merged:
            best = min(merged, key=merged.get)
            figures[f"{vname}_best_merge"] = f"{best}={merged[best]:.4g}"
    print(summary_line("model_arithmetic", **figures))
    return report
