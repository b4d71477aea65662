"""`run_demo`: the whole χ0 recipe on the simulated default, resumable, with one report at the end."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from chi0.recipe.config import RecipeConfig
from chi0.recipe.eta import RecipeClock, format_duration
from chi0.recipe.pipeline import build_steps, pretrain_step
from chi0.recipe.report import write_recipe_report
from chi0.recipe.runner import StepRunner
from chi0.utils import get_logger, read_json, summary_line, write_json
from chi0.utils.backend import make_backend
from chi0.utils.cores import free_cores, usable_cores

log = get_logger(__name__)

SHARED_PRETRAIN = "pretrain_shared"
"""Folder (in the run's output) of the pretraining every training seed fine-tunes when they share it."""


def run_demo(out: str | os.PathLike[str], config: RecipeConfig | None = None) -> dict[str, Any]:
    """Run (or resume) every step in `out`; write `out/report.md` and `out/report.json`."""
    cfg = config or RecipeConfig()
    # fail before any work when Ray is missing or its address does not answer
    make_backend(cfg.backend, address=cfg.address, workers=cfg.workers, threads=cfg.threads)
    import torch

    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / "recipe_config.json"
    if config_path.exists() and read_json(config_path) != cfg.to_json():
        log.info("%s: settings changed since the last run; changed steps are recomputed", out)
    write_json(config_path, cfg.to_json())
    t0 = time.perf_counter()

    clock = RecipeClock(cfg)
    reused = reused_steps(out, cfg)
    for name in reused:  # an earlier run finished these: what is left is the rest
        clock.finished(name, None)
    if reused:
        log.info("%d step run(s) already finished here are reused (%s): about %s of work left", len(reused),
                 ", ".join(sorted(set(reused))), format_duration(clock.eta_s()))
    if cfg.budget_s is not None and clock.total_wall > cfg.budget_s:
        log.warning("this run is estimated at %s, over the %s it is sized for (chi0.recipe.eta's cost model for "
                    "%d worker(s)); it will still run — lower --trials / --train-steps, or raise --workers on a "
                    "bigger machine", format_duration(clock.total_wall), format_duration(cfg.budget_s), cfg.workers)
    elif cfg.budget_s is not None:
        log.info("estimated %s of the %s budget", format_duration(clock.total_wall), format_duration(cfg.budget_s))
    busy = usable_cores() - free_cores()
    if busy > 0 and cfg.workers > free_cores():
        log.warning("%d of %d core(s) are busy with other work: %d worker(s) will share the rest and run slower "
                    "than the ETA says", busy, usable_cores(), cfg.workers)

    def announce(i: int, n: int, name: str, skipped: bool) -> None:
        state = "already done, reusing" if skipped else f"running ({clock.line()})"
        print(f"[{i + 1}/{n}] {name}: {state}", flush=True)

    seeds = cfg.training_seeds

    def finished(name: str, sec: float | None) -> None:
        if sec is not None:  # reused steps were counted above
            clock.finished(name, sec)

    outputs_by_seed, seconds = run_seeds(out, cfg, on_step=announce, on_done=finished)
    payload = write_recipe_report(outputs_by_seed, out, config=cfg.to_json(), seconds=seconds, seeds=list(seeds))
    verdicts = {f"claim{c['claim']}": c["verdict"] for c in payload["claims"]}
    grid = payload["models"]
    print(summary_line("chi0 demo", seconds=round(time.perf_counter() - t0, 1),
                       baseline_sr=grid["grid/baseline"]["success_rate"]["mean"],
                       chi0_sr=grid["grid/chi0"]["success_rate"]["mean"], report=str(out / "report.md"),
                       **verdicts), flush=True)
    return payload


def _seed_runners(out: Path, cfg: RecipeConfig, shared: dict[str, Any] | None) -> list[StepRunner]:
    seeds = cfg.training_seeds
    return [StepRunner(out if len(seeds) == 1 else out / f"seed_{seed}",
                       build_steps(cfg.replace(seed=seed, seeds=None), shared_pretrain=shared)) for seed in seeds]


def _shared_runner(out: Path, cfg: RecipeConfig) -> StepRunner:
    return StepRunner(out / SHARED_PRETRAIN, [pretrain_step(cfg.replace(seed=cfg.training_seeds[0], seeds=None))])


def reused_steps(out: Path, cfg: RecipeConfig) -> list[str]:
    """The steps (one entry per seed that has them) a `run_seeds` now would reuse from an earlier run in
    `out`, as `on_done` hears them; so a resumed run's ETA counts only what is left."""
    shared = None
    reused: list[str] = []
    if cfg.shares_pretrain:
        outputs = _shared_runner(out, cfg).reused_outputs()
        if "pretrain" not in outputs:
            return []  # a new pretraining: every fine-tune after it is new too
        shared, reused = outputs["pretrain"], ["pretrain"]
    for runner in _seed_runners(out, cfg, shared):
        reused += [name for name in runner.reused_outputs() if not (shared is not None and name == "pretrain")]
    return reused


def run_seeds(out: Path, cfg: RecipeConfig, on_step: Callable[[int, int, str, bool], None] | None = None,
              on_done: Callable[[str, float | None], None] | None = None
              ) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """Run (or resume) the steps of every training seed; each seed's outputs and the seconds per step summed
    over the seeds. With `cfg.shares_pretrain` the pretraining runs once, first, and every seed fine-tunes it
    (`on_done` then hears of it once)."""
    seeds = cfg.training_seeds
    outputs_by_seed: list[dict[str, Any]] = []
    seconds: dict[str, float] = {}
    shared = None
    if cfg.shares_pretrain:
        shared_runner = _shared_runner(out, cfg)
        print(f"== pretraining shared by the training seeds (seed {seeds[0]}) in {shared_runner.work}", flush=True)
        shared = shared_runner.run(on_step=on_step, on_done=on_done)["pretrain"]
        seconds.update(shared_runner.seconds())

    def finished(name: str, sec: float | None) -> None:
        if on_done and not (shared is not None and name == "pretrain"):  # the shared one was heard once
            on_done(name, sec)

    for k, (seed, runner) in enumerate(zip(seeds, _seed_runners(out, cfg, shared))):
        if len(seeds) > 1:
            print(f"== training seed {seed} ({k + 1}/{len(seeds)}) in {runner.work}", flush=True)
        outputs_by_seed.append(runner.run(on_step=on_step, on_done=finished))
        for name, sec in runner.seconds().items():
            seconds[name] = seconds.get(name, 0.0) + sec
    return outputs_by_seed, seconds
