"""`run_merge`: choose α with one or more strategies, write the merged checkpoint(s) and the report.

Output (atomic: nothing appears at `out` unless everything succeeded):
- one strategy: `out/` is the merged checkpoint (same format as the candidates) and holds
  `merge_report.json` and `merge_report.png`;
- several strategies: `out/<strategy>/` per merged checkpoint, report and plot in `out/`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chi0.arithmetic.checkpoint import open_checkpoint
from chi0.arithmetic.evaluator import LossEvaluator
from chi0.arithmetic.jax_loss import build_orbax_problem
from chi0.arithmetic.merge import (
    DEFAULT_ACCUMULATE,
    DEFAULT_CHUNK_ELEMENTS,
    accumulate_dtype,
    normalize_weights,
    open_candidates,
    write_merged,
)
from chi0.arithmetic.orbax_io import (
    DEFAULT_CHUNK_BYTES,
    looks_like_openpi_step,
    open_orbax_candidates,
    write_orbax_merged,
)
from chi0.arithmetic.report import plot_report
from chi0.arithmetic.strategies import NEEDS_LOSS, STRATEGIES, MergeProblem, StrategyResult, choose_alpha
from chi0.arithmetic.validation import build_problem, load_candidate_state
from chi0.utils import atomic_dir, get_logger, refuse_output_over_inputs, summary_line, write_result

log = get_logger(__name__)

RELATIVE_METHODS = ("task_arithmetic", "ties")
ALL_STRATEGIES = (*STRATEGIES, *RELATIVE_METHODS)
REPORT_NAME = "merge_report.json"
PLOT_NAME = "merge_report.png"


@dataclass(frozen=True)
class MergeConfig:
    """How to choose α and write the merge. Defaults follow the reference."""

    strategies: list[str] = field(default_factory=lambda: ["average"])
    weights: list[float] | None = None  # for manual, task_arithmetic, ties (default uniform)
    base: str | None = None  # base checkpoint for task_arithmetic / ties
    scale: float = 1.0  # λ of task_arithmetic / ties
    density: float = 0.2  # fraction of each task vector kept by ties
    batch_size: int = 32
    num_batches: int = 8
    seed: int = 0
    gd_iterations: int = 50
    gd_lr: float = 0.05
    gd_final_lr_factor: float = 0.01
    inverse_p: float = 2.0
    inverse_eps: float = 1e-8
    max_shard_bytes: int | None = None
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS
    accumulate: str = DEFAULT_ACCUMULATE  # "float64" or "float32": dtype of the weighted sum
    workers: int | None = None  # merge threads (None: one per CPU core)
    overwrite: bool = False
    loss: Any = None  # "module:function" (or a callable) scoring any format on the fixed batches (loss_hook)
    chunk_length: int | None = None  # action chunk of the validation batches (default: the checkpoint's config)
    orbax_chunk_bytes: int = DEFAULT_CHUNK_BYTES  # openpi JAX checkpoints: bytes of one output chunk

    def __post_init__(self) -> None:  # a MergeConfig that exists is a valid one (chi0.utils.config)
        if not self.strategies:
            raise ValueError("strategies: give at least one")
        bad = [s for s in self.strategies if s not in ALL_STRATEGIES]
        if bad:
            raise ValueError(f"strategy {bad[0]!r}: expected one of {ALL_STRATEGIES}")
        if len(set(self.strategies)) != len(self.strategies):
            raise ValueError(f"strategies: listed twice in {self.strategies}")
        accumulate_dtype(self.accumulate)  # a clear error before any work
        if any(s in RELATIVE_METHODS for s in self.strategies) and self.base is None:
            raise ValueError("strategies task_arithmetic/ties need a base checkpoint (--base)")


def _loss_name(loss: Any) -> str:
    if loss is None:
        return "chi0"
    return loss if isinstance(loss, str) else f"{getattr(loss, '__module__', '?')}:{getattr(loss, '__qualname__', loss)}"


def _strategy_options(name: str, cfg: MergeConfig) -> dict[str, Any]:
    if name in ("gradient_descent", "adaptive_gradient_descent"):
        return {"iterations": cfg.gd_iterations, "lr": cfg.gd_lr, "final_lr_factor": cfg.gd_final_lr_factor}
    if name == "inverse_loss":
        return {"p": cfg.inverse_p, "eps": cfg.inverse_eps}
    return {}


def _choose(problem: MergeProblem | None, name: str, cfg: MergeConfig, n: int) -> tuple[StrategyResult, str]:
    """(α result, weight method) for strategy `name`."""
    if name in RELATIVE_METHODS:
        alpha = normalize_weights(cfg.weights if cfg.weights is not None else np.ones(n), n)
        return StrategyResult(name, alpha.tolist(), None, params={"base": cfg.base, "scale": cfg.scale,
                                                                  **({"density": cfg.density} if name == "ties"
                                                                     else {})}), name
    if problem is None:  # average / manual without validation data: no need to load anything
        if name == "average":
            return StrategyResult("average", [1.0 / n] * n, None), "linear"
        if cfg.weights is None:
            raise ValueError("strategy 'manual' needs weights (one per candidate)")
        return StrategyResult("manual", normalize_weights(cfg.weights, n).tolist(), None,
                              params={"weights": list(cfg.weights)}), "linear"
    return choose_alpha(problem, name, weights=cfg.weights, options=_strategy_options(name, cfg)), "linear"


def run_merge(candidates: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
              config: MergeConfig | None = None, *, val: str | os.PathLike[str] | None = None,
              evaluator: LossEvaluator | None = None, val_label: str | None = None) -> dict[str, Any]:
    """Choose α with every strategy in `config.strategies`, write the merge(s) and the report.

    `val`: a LeRobot dataset for validation losses (chi0 checkpoints, or any format with `config.loss`);
    or pass any `evaluator` (`val_label` then names its data in the report).
    Returns the report dict (also written to `merge_report.json`).
    """
    cfg = config or MergeConfig()  # validated when built
    t0 = time.perf_counter()
    out = Path(out)
    if out.exists() and not cfg.overwrite:
        raise FileExistsError(f"{out} already exists (use overwrite to replace it)")
    refuse_output_over_inputs(out, [*candidates, *([cfg.base] if cfg.base else []), *([val] if val else [])])
    openpi = any(looks_like_openpi_step(c) for c in candidates)  # openpi JAX step folders (orbax params/)
    if openpi:
        relative = [s for s in cfg.strategies if s in RELATIVE_METHODS]
        if relative:
            raise ValueError(f"strategies {relative}: not available for openpi JAX checkpoints (linear merges only)")
    ckpts = open_orbax_candidates(candidates) if openpi else open_candidates(candidates)
    n = len(ckpts)
    needs_loss = any(s in NEEDS_LOSS for s in cfg.strategies)
    if needs_loss and val is None and evaluator is None:
        need = [s for s in cfg.strategies if s in NEEDS_LOSS]
        raise ValueError(f"strategies {need} need validation data (--val DATASET)")
    problem: MergeProblem | None = None
    if openpi and (val is not None or evaluator is not None):
        problem = build_orbax_problem(ckpts, val=val, evaluator=evaluator, loss=cfg.loss, batch_size=cfg.batch_size,
                                      num_batches=cfg.num_batches, seed=cfg.seed, chunk_length=cfg.chunk_length)
    elif val is not None or evaluator is not None:
        problem = build_problem(ckpts, val=val, evaluator=evaluator, batch_size=cfg.batch_size,
                                num_batches=cfg.num_batches, seed=cfg.seed,
                                accumulate=accumulate_dtype(cfg.accumulate), loss=cfg.loss,
                                chunk_length=cfg.chunk_length)
    cand_losses = problem.candidate_losses() if problem is not None else [None] * n
    results: list[tuple[StrategyResult, str]] = []
    for name in cfg.strategies:
        t_s = time.perf_counter()
        res, method = _choose(problem, name, cfg, n)
        res.params["seconds"] = time.perf_counter() - t_s
        results.append((res, method))
        log.info("strategy %s: alpha=%s loss=%s", name, np.round(res.alpha, 4).tolist(), res.merged_loss)
    single = len(results) == 1
    entries = []
    with atomic_dir(out, overwrite=cfg.overwrite) as tmp:
        for res, method in results:
            target = tmp if single else tmp / res.strategy
            target.mkdir(parents=True, exist_ok=True)
            if openpi:
                merged = write_orbax_merged(ckpts, res.alpha, target, workers=cfg.workers,
                                            chunk_bytes=cfg.orbax_chunk_bytes, accumulate=cfg.accumulate)
            else:
                merged = write_merged(ckpts, res.alpha, target, method=method, base=cfg.base, scale=cfg.scale,
                                      density=cfg.density, max_shard_bytes=cfg.max_shard_bytes,
                                      chunk_elements=cfg.chunk_elements, accumulate=cfg.accumulate,
                                      workers=cfg.workers)
            if method != "linear" and problem is not None and problem.evaluator is not None:
                # Non-linear merges are scored from the written files.
                res.merged_loss = problem.evaluator.loss(load_candidate_state(open_checkpoint(target)))
            entry = res.to_dict()
            entry["method"] = method
            entry["out"] = str(out if single else out / res.strategy)
            entry["merge"] = {k: v for k, v in merged.to_dict().items() if k not in ("out", "alpha")}
            entries.append(entry)
        cand_info = [{"name": (problem.names[i] if problem else Path(ck.path).name), "path": str(ck.path),
                      "format": ck.format, "loss": cand_losses[i]} for i, ck in enumerate(ckpts)]
        scored = [e for e in entries if e["merged_loss"] is not None]
        best = min(scored, key=lambda e: e["merged_loss"])["strategy"] if scored else None
        baselines: dict[str, Any] = {}
        if problem is not None:
            i_best = int(np.argmin(cand_losses))
            baselines["single_best"] = {"candidate": cand_info[i_best]["name"], "loss": cand_losses[i_best]}
        report = {
            "candidates": cand_info,
            "validation": None if problem is None else {
                "dataset": str(val) if val is not None else val_label, "batch_size": cfg.batch_size,
                "num_batches": getattr(problem.evaluator, "num_batches", None), "seed": cfg.seed,
                "loss": _loss_name(cfg.loss),
                "evaluations": getattr(problem.evaluator, "calls", None)},
            "strategies": entries,
            "best_strategy": best,
            "baselines": baselines,
            "config": {**asdict(cfg), "loss": None if cfg.loss is None else _loss_name(cfg.loss)},
            "seconds": time.perf_counter() - t0,
        }
        write_result(tmp / REPORT_NAME, "merge", report)
        plot_report(tmp / PLOT_NAME, cand_info, entries,
                    baselines={k: v["loss"] for k, v in baselines.items()})
    figures: dict[str, Any] = {"candidates": n, "strategies": len(entries)}
    for e in entries:
        if e["merged_loss"] is not None:
            figures[f"loss_{e['strategy']}"] = float(e["merged_loss"])
    if best is not None:
        figures["best"] = best
    print(summary_line("merge", out=str(out), **figures))
    return report
