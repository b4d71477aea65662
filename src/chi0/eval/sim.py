"""Simulated trials: run a policy on the benchmark through a deploy buffer and write trial records.

Each trial resets the benchmark env with seed `seed + i` (and re-seeds a stochastic policy's
sampling noise with it), drives it in simulated time with
`chi0.deploy`'s runtime (the env advances `latency` control steps while the policy computes),
and appends one `TrialRecord` as soon as it ends, so an interrupted run keeps its finished
trials. `duration_s` is simulated time: executed control steps / control rate.

This module composes three layers written elsewhere — `chi0.sim.make_env`,
`chi0.policy.load_policy` and the deploy runtime — and imports them only when called, so
`chi0 eval` works (log, report) even where those parts are absent; a missing part gives an
error naming it.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from chi0.eval.records import TrialRecord, append_record
from chi0.eval.rubrics import find_rubric
from chi0.utils import get_logger, progress, summary_line, write_result

log = get_logger(__name__)


class MissingPart(RuntimeError):
    """A layer `chi0 eval sim` composes (sim, policy loader, deploy runtime) is not installed/built."""


@dataclass
class SimTrialConfig:
    """What to run. `variant` defaults to `<buffer>-d<latency>`; trial i uses seed `seed + i`."""

    task: str = "transfer_cube"
    buffer: str = "smoothing"
    latency: int = 0
    trials: int = 10
    seed: int = 0
    variant: str | None = None
    init: str = "default"
    obs: str | None = None
    """"state" | "pixels"; None = what the policy consumes (pixels for its cameras at its image size)."""
    max_delta: float | None = 0.2
    """Safety layer: largest joint change per control tick (as `chi0 deploy`); None disables it."""
    perturbations: Any = None
    max_steps: int | None = None
    failure_state: str | None = None
    indicator: str | None = None
    request_every: int | None = None

    @property
    def label(self) -> str:
        return self.variant or f"{self.buffer}-d{self.latency}"


def _need(module: str, names: tuple[str, ...], part: str) -> tuple[Any, ...]:
    """Import `names` from `module`, or fail with a message that names the missing part."""
    try:
        mod = importlib.import_module(module)
        return tuple(getattr(mod, n) for n in names)
    except (ImportError, AttributeError) as exc:
        raise MissingPart(f"chi0 eval sim needs {part} ({module}.{'/'.join(names)}), which is not "
                           f"available in this install: {exc}") from None


def _deploy_parts() -> tuple[Any, Any, Any, Any]:
    try:
        return _need("chi0.deploy", ("make_buffer", "SimRobot", "run_simulated", "SimRunConfig"),
                     "the deploy runtime")
    except MissingPart:
        (make_buffer,) = _need("chi0.deploy.buffers", ("make_buffer",), "the deploy buffers")
        (sim_robot,) = _need("chi0.deploy.robot", ("SimRobot",), "the deploy simulated robot")
        run_simulated, cfg = _need("chi0.deploy.runtime", ("run_simulated", "SimRunConfig"),
                                   "the deploy runtime")
        return make_buffer, sim_robot, run_simulated, cfg


def open_policy(spec: str | os.PathLike[str] | Any, *, seed: int | None = None) -> Any:
    """A `Policy` from a checkpoint folder, a `ws://` server URL, or an object that already is one."""
    if hasattr(spec, "predict_chunk"):
        return spec
    (load_any_policy,) = _need("chi0.deploy.jobs", ("load_any_policy",), "the deploy policy loader")
    return load_any_policy(str(spec), seed=seed)


def run_sim_trials(policy: str | os.PathLike[str] | Any, out: str | os.PathLike[str],
                   config: SimTrialConfig | None = None, *, env: Any | None = None) -> dict[str, Any]:
    """Run `config.trials` simulated trials and append their records to `out` (JSONL).

    `env`: an env already made with `chi0.sim.make_env` for `config.task` (the caller keeps
    owning it, e.g. to drive an expert on the same env); by default one is made from `config`.
    Returns the job result (also written to `<out stem>.result.json`) with the summary line.
    """
    cfg = config or SimTrialConfig()
    if cfg.trials < 1:
        raise ValueError(f"trials: must be >= 1, got {cfg.trials}")
    if cfg.latency < 0:
        raise ValueError(f"latency: must be >= 0 control steps, got {cfg.latency}")
    make_buffer, sim_robot, run_simulated, run_config = _deploy_parts()
    make_buffer(cfg.buffer)  # unknown buffer names fail before any env is built
    pol = open_policy(policy, seed=cfg.seed)
    _check_rubric(cfg.task)

    robot_safety, env_kwargs_for = _need("chi0.deploy.jobs", ("robot_safety", "env_kwargs_for"),
                                         "the deploy job helpers")
    env_kwargs: dict[str, Any] = dict(env_kwargs_for(pol))
    if cfg.obs is not None:
        env_kwargs["obs"] = cfg.obs
    env_kwargs.update(init=cfg.init, seed=cfg.seed)
    if cfg.perturbations is not None:
        env_kwargs["perturbations"] = cfg.perturbations
    if cfg.max_steps is not None:
        env_kwargs["max_steps"] = cfg.max_steps
    own_env = env is None
    if own_env:
        (make_env,) = _need("chi0.sim", ("make_env",), "the simulated benchmark")
        env = make_env(cfg.task, **env_kwargs)
    robot = sim_robot(cfg.task, env=env, seed=cfg.seed)
    action_dim = getattr(getattr(pol, "metadata", None), "action_dim", None) or None
    step_bound = cfg.max_steps or _env_step_limit(env) or 2000
    out = Path(out)
    policy_name = type(policy).__name__ if hasattr(policy, "predict_chunk") else str(policy)
    records: list[TrialRecord] = []
    try:
        for i in progress(range(cfg.trials), desc=f"eval sim {cfg.task} {cfg.label}", unit="trial"):
            seed = cfg.seed + i
            options = {"failure_state": cfg.failure_state} if cfg.failure_state else None
            robot.reset(seed=seed, options=options)
            reseed = getattr(pol, "reseed", None)
            if callable(reseed):  # noise of trial i depends on its seed only, not on earlier trials
                reseed(seed)
            buffer = make_buffer(cfg.buffer)
            safety = robot_safety(robot, action_dim, cfg.max_delta)  # fresh per trial: no held action
            result = run_simulated(pol, robot, buffer, safety=safety, config=run_config(
                delay=cfg.latency, max_steps=step_bound, indicator=cfg.indicator,
                request_every=cfg.request_every))
            info = dict(result.info)
            summary = result.summary()
            extra = {"buffer": cfg.buffer, "latency": cfg.latency, "steps": result.steps, "init": cfg.init,
                     "obs": env_kwargs.get("obs"), "policy": policy_name}
            for key in ("mean_abs_jerk", "boundary_jump", "held_ticks", "requests"):
                if key in summary and summary[key] == summary[key]:  # drop NaN
                    extra[key] = summary[key]
            if cfg.failure_state:
                extra["failure_state"] = cfg.failure_state
            score = info.get("score")
            record = TrialRecord(
                task=cfg.task, variant=cfg.label, success=bool(info.get("is_success", False)),
                duration_s=float(result.steps * result.control_period), retries=int(info.get("retries", 0)),
                milestones=list(dict.fromkeys(info.get("milestones", []))), seed=seed,
                score=None if score is None else float(min(max(score, 0.0), 100.0)), extra=extra)
            append_record(out, record)
            records.append(record)
    finally:
        if own_env:
            robot.close()
    successes = sum(r.success for r in records)
    figures = {"trials": len(records), "successes": successes, "success_rate": 100.0 * successes / len(records),
               "mean_retries": sum(r.retries for r in records) / len(records),
               "sim_seconds": sum(r.duration_s for r in records)}
    line = summary_line("eval sim", task=cfg.task, variant=cfg.label, **figures)
    result_path = out.with_name(out.stem + ".result.json")
    write_result(result_path, "eval.sim", {"records": str(out), "config": asdict(cfg), **figures,
                                           "summary": line})
    return {"records": str(out), "result": str(result_path), **figures, "summary": line}


def _env_step_limit(env: Any) -> int | None:
    spec = getattr(env, "spec", None)
    limit = getattr(spec, "max_episode_steps", None) if spec is not None else None
    if limit is None:
        limit = getattr(getattr(env, "unwrapped", env), "max_steps", None)
    return int(limit) if isinstance(limit, int) and limit > 0 else None


def _check_rubric(task: str) -> None:
    """Warn when the simulator's milestones and the shipped rubric disagree (scores would differ)."""
    rubric = find_rubric(task)
    try:
        sim_ms = importlib.import_module("chi0.sim").MILESTONES.get(task)
    except (ImportError, AttributeError):
        return
    if rubric is not None and sim_ms is not None and dict(sim_ms) != dict(rubric.milestones):
        log.warning("rubric %r (%s) differs from chi0.sim.MILESTONES[%r] = %s; reports score with the rubric",
                    rubric.name, rubric.origin, task, dict(sim_ms))
