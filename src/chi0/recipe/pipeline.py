"""The χ0 recipe's steps on the simulated benchmark, each a function of its folder and earlier outputs.

Data flows: expert demos → Model Arithmetic (subsets, candidates, merges; its full-data model
is the plain-BC baseline) → Stage Advantage (estimators, labels, conditioned policy) →
Train-Deploy Alignment data (DAgger, mirror, time-scale) → pillar combinations → buffer
comparison → the ablation grid's simulated trials. Every step returns JSON-able outputs
that later steps and the report read; paths are stored as strings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from chi0 import dagger
from chi0.advantage import AdvantageTrainConfig, compare_estimators, label_dataset
from chi0.arithmetic import WorkflowConfig, run_model_arithmetic
from chi0.arithmetic.workflow import training_jobs
from chi0.data import merge_datasets, open_dataset, select_episodes, with_constant_columns
from chi0.data.augment import MirrorConfig, TimeScaleConfig, mirror_dataset, time_scale_dataset
from chi0.deploy.jobs import load_any_policy
from chi0.eval.evidence import compare_buffers, summarise_cell
from chi0.eval.sim import SimTrialConfig
from chi0.eval.summary import summarise_records
from chi0.recipe.config import BUFFERS, DAGGER_MODELS, VARIANTS, RecipeConfig
from chi0.recipe.parallel import fan_out, run_parallel
from chi0.recipe.parts import LockstepCells, make_deploy_runner, train_checkpoint
from chi0.recipe.runner import Step
from chi0.recipe.trials import run_trial_jobs
from chi0.sim import TASKS
from chi0.sim import collect as sim_collect
from chi0.sim.mirror import environment_state_mirror
from chi0.sim.tasks import mirrored_task
from chi0.train import TrainConfig
from chi0.utils import get_logger, read_json, write_json, write_result

log = get_logger(__name__)

TDA_BUFFER = "smoothing+rtc"
PLAIN_BUFFER = "sync"


def train_overrides(cfg: RecipeConfig, base: str | None, steps: int | None = None) -> dict[str, Any]:
    """The `TrainConfig` fields the recipe sets; everything else keeps the trainer's defaults.

    Every policy is a fine-tune of one pretrained `base` (as χ0 fine-tunes π0.5), which keeps
    candidates in one basin so that their weights can be merged.
    """
    steps = steps or cfg.train_steps
    out = {"steps": steps, "batch_size": cfg.batch_size, "seed": cfg.seed,
           "warmup_steps": min(100, max(1, steps // 10)), "val_every": max(steps, 1), "val_batches": 2,
           "init_checkpoint": base}
    if base is not None and cfg.fine_tune_lr is not None:
        out["lr"] = cfg.fine_tune_lr
    if cfg.max_train_time_s is not None:  # only when set: a run without it keeps its steps' fingerprints
        out["max_time_s"] = cfg.max_train_time_s
    return out


def _collect_backend(cfg: RecipeConfig) -> dict[str, Any]:
    """Demo collections run where the recipe's other fan-out runs (records do not depend on it)."""
    return {"backend": cfg.backend, "address": cfg.address}


def _train_config(cfg: RecipeConfig, base: str | None) -> Any:
    return TrainConfig(**train_overrides(cfg, base))


def _base(prev: dict[str, Any]) -> str | None:
    return prev["pretrain"]["base"]


NO_OPERATOR = -1
"""`operator_index` of frames no simulated operator made (DAgger recoveries, policy rollouts)."""


def merge_aligned(roots: list[Path], out: Path, folder: Path) -> Path:
    """`merge_datasets` of `roots` after giving each the per-frame tag columns another one has (scratch
    copies in `folder`): demos from operators carry `operator_index`, DAgger data carry `intervention`
    (1 on demos: the expert acted)."""
    if (out / "meta" / "info.json").is_file():
        return out
    fills = {"intervention": 1, "operator_index": NO_OPERATOR}
    present = {k for r in roots for k in open_dataset(r).features if k in fills}
    aligned = [with_constant_columns(r, folder / f"{out.name}_in{i}", {k: fills[k] for k in present})
               for i, r in enumerate(roots)]
    merge_datasets(aligned, out, overwrite=True)
    return out


def _ma_config(cfg: RecipeConfig, *, strategies: tuple[str, ...], full_baseline: bool, val_episodes: int,
               base: str | None) -> WorkflowConfig:
    return WorkflowConfig(n_subsets=cfg.n_subsets, seed=42, val_episodes=val_episodes, strategies=list(strategies),
                          train_overrides=train_overrides(cfg, base),
                          full_baseline=full_baseline, batch_size=cfg.batch_size, num_batches=cfg.merge_val_batches,
                          gd_iterations=cfg.gd_iterations)


def _ma(cfg: RecipeConfig, dataset: Path, out: Path, ood_val: Path, *, strategies: tuple[str, ...],
        full_baseline: bool, val_episodes: int, base: str | None) -> dict[str, Any]:
    wcfg = _ma_config(cfg, strategies=strategies, full_baseline=full_baseline, val_episodes=val_episodes, base=base)
    return run_model_arithmetic(dataset, out, wcfg, ood_val=ood_val,
                                train_many=lambda jobs: _train_all(cfg, jobs))


def _train_all(cfg: RecipeConfig, jobs: list[tuple[Any, ...]]) -> list[Path]:
    """Train `(dataset, out, TrainConfig)` jobs in `cfg.workers` processes (finished ones are reused)."""
    return [Path(p) for p in run_parallel(train_checkpoint, jobs, **fan_out(cfg))]


# ---------------------------------------------------------------- steps


def step_pretrain(cfg: RecipeConfig):
    """A base policy pretrained on a related task (the mirrored one: other arm, mirrored scene)."""

    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        related = cfg.pretrain_task or mirrored_task(cfg.task)
        if cfg.pretrain_steps <= 0 or related not in TASKS:
            return {"base": None, "task": None}
        data = folder / "pretrain_demos"
        if not (data / "meta" / "info.json").is_file():
            sim_collect.collect(data, sim_collect.CollectConfig(task=related, episodes=cfg.pretrain_episodes, obs=cfg.obs,
                                        seed=cfg.seed + 50_000, workers=cfg.workers, overwrite=True,
                                        **_collect_backend(cfg)))
        base = train_checkpoint(data, folder / "base",
                                TrainConfig(**train_overrides(cfg, None, steps=cfg.pretrain_steps)))
        return {"base": str(base), "task": related, "dataset": str(data)}

    return run


def step_demos(cfg: RecipeConfig):
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        out = folder / "demos"
        if not (out / "meta" / "info.json").is_file():
            sim_collect.collect(out, sim_collect.CollectConfig(task=cfg.task, episodes=cfg.demo_episodes, obs=cfg.obs, seed=cfg.seed,
                                       workers=cfg.workers, operators=cfg.operators, overwrite=True,
                                       **_collect_backend(cfg)))
        ds = open_dataset(out)
        collected = read_json(out / "meta" / "chi0_collect.json")
        return {"demos": str(out), "episodes": ds.num_episodes, "frames": ds.num_frames,
                "attempted": collected.get("episodes", ds.num_episodes), "operators": collected.get("operators")}

    return run


def step_heuristic_dagger(cfg: RecipeConfig):
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        raw = folder / "heuristic"
        if not (raw / "meta" / "info.json").is_file():
            dagger.collect(raw, dagger.DaggerCollectConfig(task=cfg.task, mode="heuristic", episodes=cfg.heuristic_episodes,
                                       seed=cfg.seed + 10_000, obs=cfg.obs))
        ds = open_dataset(raw)
        if ds.num_episodes < 2:
            raise ValueError(f"{raw}: heuristic DAgger kept {ds.num_episodes} episode(s); need >= 2")
        half = ds.num_episodes // 2
        val = select_episodes(raw, list(range(half)), folder / "ood_val", overwrite=True)
        train = select_episodes(raw, list(range(half, ds.num_episodes)), folder / "heuristic_train", overwrite=True)
        return {"heuristic": str(raw), "ood_val": str(val), "heuristic_train": str(train),
                "episodes": ds.num_episodes, "frames": ds.num_frames}

    return run


def step_model_arithmetic(cfg: RecipeConfig):
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        demos = Path(prev["demos"]["demos"])
        report = _ma(cfg, demos, folder, Path(prev["heuristic_dagger"]["ood_val"]), strategies=cfg.merge_strategies,
                     full_baseline=True, val_episodes=max(2, cfg.demo_episodes // 10), base=_base(prev))
        split_dir = folder / "split"
        return {"report": str(folder / "model_arithmetic_report.json"),
                "full_data": str(folder / "full_data"),
                "in_domain_val": str(split_dir / report["split"]["val_dir"]),
                "baseline": report["full_baseline"],
                "candidates": report["candidates"],
                "validation": {name: {model: {k: v for k, v in row.items() if k != "alpha"} | {
                    "alpha": row.get("alpha")} for model, row in ev["models"].items()}
                    for name, ev in report["validation"].items()}}

    return run


def step_stage_advantage(cfg: RecipeConfig):
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        ma = prev["model_arithmetic"]
        train_data, heldout = Path(ma["full_data"]), Path(ma["in_domain_val"])
        est_dir = folder / "estimators"
        comparison = compare_estimators(train_data, heldout, out_dir=est_dir, seeds=cfg.estimator_seeds,
                                        config=AdvantageTrainConfig(steps=cfg.estimator_steps, seed=cfg.seed),
                                        interval=cfg.advantage_interval, top=cfg.advantage_top, per_stage=True)
        seed0 = cfg.estimator_seeds[0]
        labelled: dict[str, str] = {}
        for variant in ("stage", "direct", "value"):
            out = folder / f"demos_{variant}_labelled"
            if not (out / "meta" / "info.json").is_file():
                label_dataset(train_data, est_dir / variant / f"seed{seed0}", out, interval=cfg.advantage_interval,
                              top=cfg.advantage_top, per_stage=True, overwrite=True)
            labelled[variant] = str(out)
        sa, direct, value = _train_all(cfg, [(labelled[v], folder / f"policy_{v}", _train_config(cfg, _base(prev)))
                                             for v in ("stage", "direct", "value")])
        return {"comparison": str(est_dir / "comparison.json"), "rows": comparison["rows"],
                "stage_estimator": str(est_dir / "stage" / f"seed{seed0}"),
                "labelled": labelled, "policy_stage": str(sa), "policy_direct": str(direct),
                "policy_value": str(value)}

    return run


def step_tda_data(cfg: RecipeConfig):
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        ma, hd = prev["model_arithmetic"], prev["heuristic_dagger"]
        baseline = ma["baseline"]
        standard = folder / "standard"
        if not (standard / "meta" / "info.json").is_file():
            dagger.collect(standard, dagger.DaggerCollectConfig(task=cfg.task, mode="standard", episodes=cfg.standard_episodes,
                                            seed=cfg.seed + 20_000, obs=cfg.obs, keep_failed=True),
                    policy=load_any_policy(baseline, seed=cfg.seed),
                    runner=make_deploy_runner(TDA_BUFFER, cfg.latency, request_every=cfg.request_every))
        demos_i = with_constant_columns(Path(ma["full_data"]), folder / "demos_intervention", {"intervention": 1})
        plus_heuristic = merge_aligned([demos_i, Path(hd["heuristic_train"])], folder / "demos_heuristic", folder)
        dagger_all = merge_aligned([plus_heuristic, standard], folder / "demos_dagger", folder)
        mirrored = folder / "demos_dagger_mirror"
        if not (mirrored / "meta" / "info.json").is_file():
            mirror_dataset(dagger_all, mirrored, config=MirrorConfig(
                ratio=cfg.mirror_ratio, merge=True, seed=cfg.seed, environment_state="custom",
                environment_state_mirror=environment_state_mirror(cfg.task)), overwrite=True)
        tda = folder / "tda_data"
        if not (tda / "meta" / "info.json").is_file():
            time_scale_dataset(mirrored, tda, config=TimeScaleConfig(factor=2, ratio=cfg.time_scale_ratio, merge=True,
                                                                     seed=cfg.seed), overwrite=True)
        sizes = {name: open_dataset(p).num_frames for name, p in
                 (("demos", demos_i), ("standard", standard), ("demos_heuristic", plus_heuristic),
                  ("demos_dagger", dagger_all), ("tda_data", tda))}
        heuristic_policy, tda_policy = _train_all(cfg, [
            (plus_heuristic, folder / "policy_heuristic", _train_config(cfg, _base(prev))),
            (tda, folder / "policy_tda", _train_config(cfg, _base(prev)))])
        return {"tda_data": str(tda), "demos_heuristic": str(plus_heuristic), "frames": sizes,
                "policy_heuristic": str(heuristic_policy), "policy_tda": str(tda_policy)}

    return run


def step_combinations(cfg: RecipeConfig):
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        sa, tda, hd = prev["stage_advantage"], prev["tda_data"], prev["heuristic_dagger"]
        ood_val = Path(hd["ood_val"])
        tda_sa = folder / "tda_stage_labelled"
        if not (tda_sa / "meta" / "info.json").is_file():
            label_dataset(tda["tda_data"], sa["stage_estimator"], tda_sa, interval=cfg.advantage_interval,
                          top=cfg.advantage_top, per_stage=True, overwrite=True)
        combos = {"MA+SA": Path(sa["labelled"]["stage"]), "MA+TDA": Path(tda["tda_data"]), "chi0": tda_sa}
        # every training of the step in one parallel batch (10 jobs: 5 rounds on 2 workers, not 1 + 3 x 2)
        ma_kwargs = {"strategies": ("greedy",), "full_baseline": False, "val_episodes": 0, "base": _base(prev)}
        jobs = [(tda_sa, folder / "policy_sa_tda", _train_config(cfg, _base(prev)))]
        for name, data in combos.items():
            jobs += training_jobs(data, folder / name.replace("+", "_"), _ma_config(cfg, **ma_kwargs)).jobs
        sa_tda = _train_all(cfg, jobs)[0]
        merged: dict[str, str] = {}
        for name, data in combos.items():  # their candidates are trained: the merges reuse them
            report = _ma(cfg, data, folder / name.replace("+", "_"), ood_val, **ma_kwargs)
            merged[name] = report["validation"]["ood"]["models"]["greedy"]["checkpoint"]
        return {"policy_sa_tda": str(sa_tda), "merged": merged, "tda_stage_labelled": str(tda_sa)}

    return run


def _buffer_cells(checkpoint: str, buffer: str, kwargs: dict[str, Any], path: str) -> list[dict[str, Any]]:
    """One buffer's cells over one range of trial seeds (a worker-process job), with their episodes' summaries,
    kept in `path`: a run stopped mid-step redoes only the shards it had not finished."""
    if Path(path).is_file():
        return read_json(path)["cells"]
    cells = LockstepCells()
    try:
        table = compare_buffers(load_any_policy(checkpoint, seed=kwargs.pop("policy_seed")), buffers=[buffer],
                                run_cell=cells, keep_episodes=True, **kwargs)
    finally:
        cells.close()
    write_json(path, {"buffer": buffer, "seed": kwargs["seed"], "cells": table["cells"]})
    return table["cells"]


def step_buffers(cfg: RecipeConfig):
    """Every buffer at the recipe's delays on the same paired trials, in shards of `cfg.trial_shard` trials
    (a finer progress bar, balanced workers, resumable per shard); the shards' episodes are joined in seed
    order into one cell per buffer × delay, as one unsharded table would have them."""
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        ckpt = prev["tda_data"]["policy_tda"]
        seed, total = cfg.seed + 30_000, cfg.buffer_trials
        kwargs = {"task": cfg.task, "delays": list(cfg.buffer_delays), "max_steps": cfg.max_steps,
                  "policy_seed": cfg.seed, "env_kwargs": {"perturbations": cfg.perturbations}}
        starts = range(0, total, cfg.trial_shard)
        sizes = [(lo, min(cfg.trial_shard, total - lo)) for lo in starts]
        # a shard's file names its seed range: kept shards of another split are never joined in
        jobs = [(ckpt, b, {**kwargs, "seed": seed + lo, "episodes": n}, str(folder / f"cells_{b}_{lo}+{n}.json"))
                for b in BUFFERS for lo, n in sizes]
        episodes: dict[tuple[str, int], list[dict[str, Any]]] = {}
        for shard in run_parallel(_buffer_cells, jobs, **fan_out(cfg)):
            for cell in shard:
                episodes.setdefault((cell["buffer"], cell["delay"]), []).extend(cell["episode_summaries"])
        cells = [summarise_cell(b, d, eps) for (b, d), eps in episodes.items()]
        kwargs.update(seed=seed, episodes=total)
        write_result(folder / "deploy_compare.json", "deploy_compare", {"policy": ckpt, "cells": cells, **kwargs})
        return {"table": str(folder / "deploy_compare.json"), "policy": ckpt, "cells": cells}

    return run


GRID_SEED = 40_000
"""The evaluation's trial seeds start at `cfg.seed + GRID_SEED` (the buffers' at +30 000, DAgger's at +20 000)."""


def model_trials(cfg: RecipeConfig, name: str, spec: dict[str, Any], *, trials: int, seed: int) -> SimTrialConfig:
    """How the recipe evaluates one model (`spec`: checkpoint, buffer, indicator): its task, delay, request
    rate, perturbations and limit, the same for every model so that trial i is paired across models."""
    return SimTrialConfig(task=cfg.task, buffer=spec["buffer"], latency=cfg.latency, trials=trials, seed=seed,
                          variant=name, perturbations=cfg.perturbations, max_steps=cfg.max_steps,
                          indicator=spec["indicator"], request_every=cfg.request_every)


def dagger_models(ma: dict[str, Any], tda: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Claim 5's two models (`DAGGER_MODELS`): the full-data baseline and the demos + heuristic DAgger policy."""
    return {"grid/baseline": {"checkpoint": ma["baseline"], "buffer": PLAIN_BUFFER, "indicator": None},
            "dagger/heuristic": {"checkpoint": tda["policy_heuristic"], "buffer": PLAIN_BUFFER, "indicator": None}}


def grid_models(prev: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Every model the evaluation step runs: the ablation grid plus the pillars' own comparisons."""
    ma, sa, tda, combo = (prev["model_arithmetic"], prev["stage_advantage"], prev["tda_data"], prev["combinations"])
    ood = ma["validation"]["ood"]
    grid_ckpt = {"baseline": ma["baseline"], "MA": ood["greedy"]["checkpoint"], "SA": sa["policy_stage"],
                 "TDA": tda["policy_tda"], "MA+SA": combo["merged"]["MA+SA"], "MA+TDA": combo["merged"]["MA+TDA"],
                 "SA+TDA": combo["policy_sa_tda"], "chi0": combo["merged"]["chi0"]}
    models: dict[str, dict[str, Any]] = {}
    for variant, pillars in VARIANTS.items():
        models[f"grid/{variant}"] = {"checkpoint": grid_ckpt[variant],
                                     "buffer": TDA_BUFFER if "TDA" in pillars else PLAIN_BUFFER,
                                     "indicator": "positive" if "SA" in pillars else None}
    for val_name, rows in ma["validation"].items():
        for model, row in rows.items():
            if model in ("full_data",):
                continue
            key = f"ma/{model}" if model == "single_best" else f"ma/{val_name}/{model}"
            models[key] = {"checkpoint": row["checkpoint"], "buffer": PLAIN_BUFFER, "indicator": None}
    models["ma/full_data"] = {"checkpoint": ma["baseline"], "buffer": PLAIN_BUFFER, "indicator": None}
    models["sa/direct"] = {"checkpoint": sa["policy_direct"], "buffer": PLAIN_BUFFER, "indicator": "positive"}
    models["sa/value"] = {"checkpoint": sa["policy_value"], "buffer": PLAIN_BUFFER, "indicator": "positive"}
    models["dagger/heuristic"] = dagger_models(ma, tda)["dagger/heuristic"]
    return models


def step_evaluate(cfg: RecipeConfig):
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        specs = grid_models(prev)
        jobs: dict[tuple[str, str, str | None], tuple[str, Path, Any]] = {}
        for name, spec in specs.items():
            key = (spec["checkpoint"], spec["buffer"], spec["indicator"])
            if key not in jobs:  # the same model run the same way is evaluated once
                records = folder / (name.replace("/", "__").replace("+", "_") + ".jsonl")
                jobs[key] = (spec["checkpoint"], records,
                             model_trials(cfg, name, spec, trials=cfg.trials, seed=cfg.seed + GRID_SEED))
        done = run_trial_jobs(list(jobs.values()), cfg)
        summaries = {key: summarise_records(path) for key, path in zip(jobs, done)}
        results = {name: {**spec, **summaries[(spec["checkpoint"], spec["buffer"], spec["indicator"])]}
                   for name, spec in specs.items()}
        return {"models": results}

    return run


def step_dagger_trials(cfg: RecipeConfig):
    """Claim 5's two models on `dagger_trials - trials` more paired trials, the seeds after the grid's, run
    exactly as the evaluation step runs them: its own step, so asking for more does not redo the grid."""
    def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
        more = max(0, cfg.dagger_trials - cfg.trials)
        first_seed = cfg.seed + GRID_SEED + cfg.trials
        if not more:
            return {"trials": 0, "first_seed": first_seed, "models": {}}
        specs = dagger_models(prev["model_arithmetic"], prev["tda_data"])
        jobs = [(specs[name]["checkpoint"], folder / (name.replace("/", "__") + ".jsonl"),
                 model_trials(cfg, name, specs[name], trials=more, seed=first_seed)) for name in DAGGER_MODELS]
        done = run_trial_jobs(jobs, cfg)
        return {"trials": more, "first_seed": first_seed,
                "models": {name: {"records": path, **summarise_records(path)} for name, path in zip(DAGGER_MODELS, done)}}

    return run


# The config fields each step's result depends on (a change reruns that step and every step after it
# that reads it, STEP_AFTER).
STEP_FIELDS: dict[str, tuple[str, ...]] = {
    "pretrain": ("task", "obs", "seed", "pretrain_task", "pretrain_episodes", "pretrain_steps", "batch_size"),
    "demos": ("demo_episodes", "operators"),
    "heuristic_dagger": ("heuristic_episodes",),
    "model_arithmetic": ("train_steps", "batch_size", "fine_tune_lr", "n_subsets", "merge_strategies", "merge_val_batches",
                         "gd_iterations"),
    "stage_advantage": ("estimator_steps", "estimator_seeds", "advantage_interval", "advantage_top"),
    "tda_data": ("standard_episodes", "mirror_ratio", "time_scale_ratio", "latency", "request_every"),
    "combinations": (),
    "buffers": ("buffer_delays", "buffer_trials", "slip_prob", "action_noise", "max_steps"),
    "evaluate": ("trials", "latency", "request_every", "slip_prob", "action_noise", "max_steps"),
    "dagger_trials": ("dagger_trials", "trials", "latency", "request_every", "slip_prob", "action_noise", "max_steps"),
}

STEP_AFTER: dict[str, tuple[str, ...]] = {
    "pretrain": (),
    "demos": (),
    "heuristic_dagger": (),
    "model_arithmetic": ("pretrain", "demos", "heuristic_dagger"),
    "stage_advantage": ("model_arithmetic",),
    "tda_data": ("model_arithmetic",),
    "combinations": ("stage_advantage", "tda_data"),
    "buffers": ("tda_data",),
    "evaluate": ("combinations",),
    "dagger_trials": ("model_arithmetic", "tda_data"),
}
"""The steps whose outputs each step reads (with theirs): more buffer trials do not redo the grid's evaluation."""

STEP_FUNCTIONS = {
    "pretrain": step_pretrain,
    "demos": step_demos,
    "heuristic_dagger": step_heuristic_dagger,
    "model_arithmetic": step_model_arithmetic,
    "stage_advantage": step_stage_advantage,
    "tda_data": step_tda_data,
    "combinations": step_combinations,
    "buffers": step_buffers,
    "evaluate": step_evaluate,
    "dagger_trials": step_dagger_trials,
}


def build_steps(cfg: RecipeConfig, shared_pretrain: dict[str, Any] | None = None) -> list[Step]:
    """The recipe as resumable steps, in order. `shared_pretrain`: the outputs of a pretraining run once
    for every training seed (`RecipeConfig.share_pretrain`), which this seed's pretrain step hands on."""
    settings = cfg.to_json()
    steps = [Step(name, make(cfg), {k: settings[k] for k in STEP_FIELDS[name]}, after=STEP_AFTER[name])
             for name, make in STEP_FUNCTIONS.items()]
    if shared_pretrain is not None:
        outputs = dict(shared_pretrain)
        steps[0] = Step("pretrain", lambda folder, prev: dict(outputs), {"shared": outputs}, after=())
    return steps


def pretrain_step(cfg: RecipeConfig) -> Step:
    """The pretrain step alone (run once when the training seeds share it)."""
    return build_steps(cfg)[0]
