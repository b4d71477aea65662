"""How the pillars are wired together: training, simulated evaluation and the deploy runner.

Pillars never import one another; jobs that need several of them (the recipe, DAgger
evidence, standard DAgger collection) get these composed parts from here.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any


def make_deploy_runner(buffer: str = "smoothing", delay: int = 0, max_delta: float | None = 0.2,
                       request_every: int | None = None) -> Callable[[Any, Any, int], Any]:
    """The deploy runtime as a DAgger `PolicyRunner`: `(policy, robot, max_steps) -> RunResult`.

    `request_every`: control ticks between policy requests (None = back-to-back, as `chi0 deploy`).
    """
    from chi0.deploy.buffers import make_buffer
    from chi0.deploy.jobs import robot_safety
    from chi0.deploy.runtime import SimRunConfig, run_simulated

    def run(policy: Any, robot: Any, max_steps: int) -> Any:
        safety = robot_safety(robot, policy.metadata.action_dim, max_delta)
        return run_simulated(policy, robot, make_buffer(buffer),
                             config=SimRunConfig(delay=delay, max_steps=max_steps, request_every=request_every),
                             safety=safety)

    return run


def summarise_records(records_path: str | Path) -> dict[str, Any]:
    """SR / throughput / retry cost / score (mean ± SE) of one trial-record file."""
    from chi0.eval.metrics import average_score, retry_cost, success_rate, throughput
    from chi0.eval.records import read_records

    recs = read_records(records_path)
    scores = [r.score if r.score is not None else 0.0 for r in recs]
    return {"success_rate": success_rate([r.success for r in recs]).to_dict(),
            "throughput": throughput([r.success for r in recs], [r.duration_s for r in recs]).to_dict(),
            "retry_cost": retry_cost([r.retries for r in recs]).to_dict(),
            "average_score": average_score(scores).to_dict(), "trials": len(recs),
            "records": str(records_path)}


def train_checkpoint(dataset: str | Path, out: str | Path, config: Any) -> Path:
    """Train the built-in policy unless `out` already holds a finished checkpoint (resume)."""
    from chi0.train import train_policy

    out = Path(out)
    if (out / "config.json").is_file() and (out / "model.safetensors").is_file():
        return out
    return Path(train_policy(dataset, out, config).checkpoint)


def default_evidence_parts(*, train_steps: int = 2000, trials: int = 10, buffer: str = "smoothing",
                           seed: int = 0, request_every: int | None = 10) -> dict[str, Any]:
    """The built-in trainer, the simulated evaluation and the deploy runtime, as DAgger evidence needs them."""
    from chi0.deploy.jobs import load_any_policy
    from chi0.eval.sim import SimTrialConfig, run_sim_trials
    from chi0.train import TrainConfig

    def train_fn(dataset: Path, out: Path) -> Path:
        return train_checkpoint(dataset, out, TrainConfig(steps=train_steps, seed=seed))

    def eval_fn(ckpt: Path, task: str, perturbations: Any, out: Path) -> dict[str, Any]:
        records = out / "trials.jsonl"
        if records.exists():
            records.unlink()
        run_sim_trials(ckpt, records, SimTrialConfig(task=task, trials=trials, buffer=buffer, seed=seed,
                                                       perturbations=perturbations, request_every=request_every))
        return summarise_records(records)

    return {"train_fn": train_fn, "eval_fn": eval_fn, "load_policy": lambda p: load_any_policy(str(p), seed=seed),
            "runner": make_deploy_runner(buffer, request_every=request_every)}
