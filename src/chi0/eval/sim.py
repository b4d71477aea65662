"""Simulated trials: run a policy on the benchmark through a deploy buffer and write trial records.

Each trial resets a benchmark env with seed `seed + i` (and re-seeds a stochastic policy's
sampling noise with it), runs one `chi0.deploy.episode` episode in simulated time (the env
advances `latency` control steps while the policy computes), and appends one `TrialRecord` as soon as it and the trials before it end, so an interrupted run keeps
its finished trials. By default `batch` envs run in lockstep with one batched policy call per tick
(`chi0.deploy.episode.run_lockstep`); the records are the same as one trial at a time.
`duration_s` is simulated time: executed control steps / control rate.

Early ends (`early_end`, on by default; docs/eval.md "Early ends"): a trial that can no longer succeed
stops with its `end_reason` — the task family's check (`object_off_table`, `towel_on_floor`) or no
progress for `no_progress_s` — and every record says how its trial ended and its longest stall, so
any run's records show offline whether the rule would have cut a success (`would_cut_successes`).

Evaluation sits above deploy and sim in the layers (docs/DESIGN.md): it composes the simulator
(`chi0.sim.make_env`), the policy loader and the deploy episode. A pillar that needs evaluation
(Model Arithmetic's simulated check, DAgger evidence) is handed an `eval_fn` built from this by
the recipe or the CLI, so it never imports evaluation itself.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from chi0.deploy.buffers import make_buffer
from chi0.deploy.episode import EpisodeConfig, RunResult, env_kwargs_for, noise_streams, run_lockstep
from chi0.deploy.indicator import check_cfg_scale, resolve_indicator
from chi0.deploy.jobs import load_any_policy
from chi0.deploy.ticks import env_step_limit
from chi0.eval.env_workers import auto_env_workers, close_shared_hosts, hosted_robots
from chi0.eval.records import TrialRecord, append_record
from chi0.eval.rubrics import find_rubric
from chi0.eval.video import VIDEO_FORMATS, VIDEO_SIZE, RecordingRobot, video_path
from chi0.sim import MILESTONES, SimRobot, get_family, make_env
from chi0.sim.model import CONTROL_HZ
from chi0.utils import get_logger, progress, summary_line, write_result

log = get_logger(__name__)

NO_PROGRESS_S = 25.0
"""Default seconds without progress (score, milestones or live stage rising) that end a trial early,
where the task family sets none: 2.3x the longest stall of a successful operator episode on
handover_bin (11.0 s), 2.7x on transfer_cube (9.2 s); towel_fold sets 45 s (docs/eval.md "Early ends")."""


@dataclass(frozen=True)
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
    cfg_scale: float | None = None
    """Classifier-free guidance weight β for advantage-conditioned policies (None: plain conditioning)."""
    video: int = 0
    """Render the first `video` trials to video files beside the records (chi0.eval.video)."""
    video_format: str = "mp4"
    """"mp4" (H.264 at the control rate) or "gif" (small looping clips a report can embed)."""
    video_size: tuple[int, int] | None = None
    """Video frame (height, width); None: 240×320."""
    video_every: int = 1
    """Film every `video_every`-th control tick (GIFs stay small with 4)."""
    batch: int = 32
    """Environments run in lockstep, their chunk requests answered by one batched policy call
    (`chi0.deploy.episode.run_lockstep`); 1 = one trial at a time (the same records, slower)."""
    env_workers: int | None = None
    """Processes the lockstep environments step in (`chi0.eval.env_workers`); 0 = in this process;
    None = `auto_env_workers` (in-process wherever workers measured slower). The same records."""
    early_end: bool = True
    """End a trial that can no longer succeed (the task's check, or no progress for `no_progress_s`)
    with its `end_reason`; off: every trial runs to success or its limit, and the records say where
    the rules would have ended it (`extra.would_end`). Trials that could still succeed are the same."""
    no_progress_s: float | None = None
    """Simulated seconds without progress that end a trial (with `early_end`); None: the task family's
    (`TaskFamily.no_progress_s`; towel_fold 45 s) or else `NO_PROGRESS_S`; 0: no such rule (only the
    task's check ends a trial early)."""

    def __post_init__(self) -> None:  # a SimTrialConfig that exists is a valid one (chi0.utils.config)
        if self.trials < 1:
            raise ValueError(f"trials: must be >= 1, got {self.trials}")
        if self.latency < 0:
            raise ValueError(f"latency: must be >= 0 control steps, got {self.latency}")
        if self.video < 0:
            raise ValueError(f"video: must be >= 0 trials, got {self.video}")
        if self.video and self.video_format not in VIDEO_FORMATS:
            raise ValueError(f"video format {self.video_format!r}: expected one of {', '.join(VIDEO_FORMATS)}")
        if self.env_workers is not None and self.env_workers < 0:
            raise ValueError(f"env_workers: must be >= 0 processes (0 = in this process), got {self.env_workers}")
        if self.env_workers and self.video:
            raise ValueError("video: filmed trials step in this process; use env_workers=0 (or None) with video")
        if self.batch < 1:
            raise ValueError(f"batch: must be >= 1 environment (1 = one trial at a time), got {self.batch}")
        if self.no_progress_s is not None and not self.no_progress_s >= 0:
            raise ValueError(f"no_progress_s: must be >= 0 seconds (0 = no such rule; None = "
                             f"the task's), got {self.no_progress_s}")
        make_buffer(self.buffer)  # unknown buffer names fail before any env is built

    @property
    def label(self) -> str:
        return self.variant or f"{self.buffer}-d{self.latency}"

    @property
    def no_progress_limit_s(self) -> float | None:
        """The no-progress rule's seconds in force (None: no such rule)."""
        s = self.no_progress_s
        if s is None:
            try:
                s = get_family(self.task).no_progress_s
            except KeyError:  # not a registered task: make_env refuses it with the list of tasks
                s = None
        s = NO_PROGRESS_S if s is None else float(s)
        return s if s > 0 else None

    def episode(self, max_steps: int, control_hz: float = CONTROL_HZ) -> EpisodeConfig:
        """How each trial runs in the deploy episode loop."""
        limit = self.no_progress_limit_s
        return EpisodeConfig(buffer=self.buffer, delay=self.latency, max_steps=max_steps, indicator=self.indicator,
                             request_every=self.request_every, max_delta=self.max_delta, early_end=self.early_end,
                             no_progress_steps=None if limit is None else max(1, round(limit * control_hz)))


def open_policy(spec: str | os.PathLike[str] | Any, *, seed: int | None = None, cfg_scale: float | None = None
                ) -> Any:
    """A `Policy` from a checkpoint folder, a `ws://` server URL, or an object that already is one."""
    if hasattr(spec, "predict_chunk"):
        return spec
    check_cfg_scale(str(spec), cfg_scale)
    return load_any_policy(str(spec), seed=seed, **({"cfg_scale": cfg_scale} if cfg_scale is not None else {}))


def run_sim_trials(policy: str | os.PathLike[str] | Any, out: str | os.PathLike[str],
                   config: SimTrialConfig | None = None, *, env: Any | None = None,
                   on_trial: Callable[[int, RunResult], None] | None = None) -> dict[str, Any]:
    """Run `config.trials` simulated trials and append their records to `out` (JSONL).

    `env`: an env already made with `chi0.sim.make_env` for `config.task` (the caller keeps
    owning it, e.g. to drive an expert on the same env); trials then run one at a time on it. By
    default envs are made from `config`: `config.batch` of them in lockstep
    when the policy batches (`predict_chunks` with per-trial `noise_stream`s), else one (both through
    `chi0.deploy.episode.run_lockstep`). Records are written in trial order either way and are the
    same for the same seeds. Returns the job result (also written to `<out stem>.result.json`).
    `on_trial(index, result)`: called with each finished trial's `RunResult` (its executed actions,
    progress ticks), in the order trials finish — benchmarks replay them, tests read the progress.
    """
    cfg = config or SimTrialConfig()  # validated when built
    pol = open_policy(policy, seed=cfg.seed, cfg_scale=cfg.cfg_scale)
    indicator, note = resolve_indicator(pol, cfg.indicator)
    print(f"eval sim: {note}", flush=True)
    _check_rubric(cfg.task)

    env_kwargs: dict[str, Any] = dict(env_kwargs_for(pol))
    if cfg.obs is not None:
        env_kwargs["obs"] = cfg.obs
    env_kwargs.update(init=cfg.init, seed=cfg.seed)
    if cfg.perturbations is not None:
        env_kwargs["perturbations"] = cfg.perturbations
    if cfg.max_steps is not None:
        env_kwargs["max_steps"] = cfg.max_steps
    # lockstep only pays with a policy that answers many rows in one call (a ws:// server or a
    # scripted policy is asked row by row anyway, and its noise, if any, is not per trial)
    can_batch = noise_streams(pol, []) is not None
    n_envs = 1 if env is not None or not can_batch else min(cfg.batch, cfg.trials)
    workers = 0 if n_envs == 1 else cfg.env_workers
    first = env if env is not None else make_env(cfg.task, **env_kwargs)  # bad settings fail here, not in a worker
    step_bound = cfg.max_steps or env_step_limit(first) or 2000
    if workers is None:
        workers = auto_env_workers(n_envs, delay=cfg.latency, env_steps=cfg.trials * step_bound,
                                   video=cfg.video > 0)
    hosts = None
    if workers > 0:
        first.close()
        hosts, robots = hosted_robots(cfg.task, n_envs, workers, env_kwargs, seed=cfg.seed)
    else:
        envs = [first] + [make_env(cfg.task, **env_kwargs) for _ in range(n_envs - 1)]
        robots = [SimRobot(cfg.task, env=e, seed=cfg.seed) for e in envs]
    out = Path(out)
    policy_name = type(policy).__name__ if hasattr(policy, "predict_chunk") else str(policy)
    records: list[TrialRecord] = []
    period = float(getattr(robots[0], "control_period", 1.0 / CONTROL_HZ))
    episode = replace(cfg.episode(step_bound, control_hz=1.0 / period), indicator=indicator)
    options = {"failure_state": cfg.failure_state} if cfg.failure_state else None
    seeds = [cfg.seed + i for i in range(cfg.trials)]
    filming: dict[int, RecordingRobot] = {}

    def reset(robot: SimRobot, index: int) -> Any:
        trial_robot: Any = robot
        if index < cfg.video:
            trial_robot = filming[index] = RecordingRobot(
                robot, video_path(out, cfg.label, seeds[index], cfg.video_format), every=cfg.video_every,
                size=tuple(cfg.video_size or VIDEO_SIZE), fmt=cfg.video_format)
        trial_robot.reset(seed=seeds[index], options=options)
        reseed = getattr(pol, "reseed", None)
        if callable(reseed):  # noise of trial i depends on its seed only, not on earlier trials
            reseed(seeds[index])
        return trial_robot

    done: dict[int, TrialRecord] = {}
    bar = progress(total=cfg.trials, desc=f"eval sim {cfg.task} {cfg.label}", unit="trial")

    def finished(index: int, result: RunResult) -> None:
        if on_trial is not None:
            on_trial(index, result)
        video = filming.pop(index).finish() if index in filming else None
        done[index] = _record(cfg, seeds[index], result, obs=env_kwargs.get("obs"), policy_name=policy_name,
                              indicator=indicator, video=video)
        bar.update(1)
        while len(records) in done:  # append in trial order, each as soon as those before it are in
            record = done.pop(len(records))
            append_record(out, record)
            records.append(record)

    try:
        # one pool of `n_envs` robots (one robot: trials one at a time), a fresh buffer and safety layer per trial
        run_lockstep(pol, robots, seeds, episode, finished, reset=reset,
                     dispatch=None if hosts is None else hosts.dispatch)
    finally:
        bar.close()
        for recorder in filming.values():  # trials that did not finish leave no half video
            recorder.abort()
        if env is None:
            for robot in robots:
                robot.close()
        if hosts is not None and not hosts.alive():  # a run that stopped part-way leaves no half-stepped envs
            close_shared_hosts()
    return trials_result(out, cfg, records)


def end_reason_counts(records: list[TrialRecord]) -> dict[str, int]:
    """How many trials ended each way (records without an `end_reason` are left out)."""
    return dict(Counter(r.end_reason for r in records if r.end_reason is not None))


def would_cut_successes(records: list[TrialRecord], no_progress_s: float | None = None) -> list[int | None]:
    """Seeds of the successful trials that an early end would have cut: a task check that fired before
    the success (`extra.would_end`), or — given `no_progress_s` — a stall of that length or longer
    (`extra.longest_stall_s`). Checks the rule offline on any run's records; empty is the claim."""
    cut = []
    for r in records:
        if not r.success:
            continue
        would = (r.extra or {}).get("would_end") or {}
        stall = (r.extra or {}).get("longest_stall_s")
        hopeless = would.get("reason") not in (None, "no_progress")
        stalled = no_progress_s is not None and stall is not None and stall >= no_progress_s - 1e-9
        if hopeless or stalled:
            cut.append(r.seed)
    return cut


def trials_result(out: Path, cfg: SimTrialConfig, records: list[TrialRecord], **facts: Any) -> dict[str, Any]:
    """The job result of a run's `records` (also written to `<out stem>.result.json`), with its summary line."""
    successes = sum(r.success for r in records)
    figures = {"trials": len(records), "successes": successes, "success_rate": 100.0 * successes / len(records),
               "mean_retries": sum(r.retries for r in records) / len(records),
               "sim_seconds": sum(r.duration_s for r in records)}
    line = summary_line("eval sim", task=cfg.task, variant=cfg.label, **figures)
    early = {"early_end": cfg.early_end, "no_progress_s": cfg.no_progress_limit_s,
             "end_reasons": end_reason_counts(records),
             "would_cut_successes": would_cut_successes(records, cfg.no_progress_limit_s)}
    result_path = out.with_name(out.stem + ".result.json")
    write_result(result_path, "eval.sim", {"records": str(out), "config": asdict(cfg), **figures, **early, **facts,
                                           "summary": line})
    return {"records": str(out), "result": str(result_path), **figures, **early, "summary": line}


def _record(cfg: SimTrialConfig, seed: int, result: RunResult, *, obs: str | None, policy_name: str,
            indicator: str | None, video: Path | None) -> TrialRecord:
    """The trial record of one finished episode (the same whichever runner ran it)."""
    info = dict(result.info)
    summary = result.summary()
    extra = {"buffer": cfg.buffer, "latency": cfg.latency, "steps": result.steps, "init": cfg.init,
             "indicator": indicator or "none", "obs": obs, "policy": policy_name}
    for key in ("mean_abs_jerk", "boundary_jump", "held_ticks", "requests"):
        if key in summary and summary[key] == summary[key]:  # drop NaN
            extra[key] = summary[key]
    if result.longest_stall is not None:  # ticks in a row without progress: the no-progress rule, offline
        extra["longest_stall_s"] = round(result.longest_stall * result.control_period, 6)
    if result.would_end is not None and result.would_end[0] != result.end_reason:  # early ends were off
        extra["would_end"] = {"reason": result.would_end[0],
                              "at_s": round(result.would_end[1] * result.control_period, 6)}
    if cfg.failure_state:
        extra["failure_state"] = cfg.failure_state
    if video is not None:
        extra["video"] = str(video)
    score = info.get("score")
    return TrialRecord(
        task=cfg.task, variant=cfg.label, success=bool(info.get("is_success", False)),
        duration_s=float(result.steps * result.control_period), retries=int(info.get("retries", 0)),
        milestones=list(dict.fromkeys(info.get("milestones", []))), seed=seed,
        score=None if score is None else float(min(max(score, 0.0), 100.0)), end_reason=result.end_reason,
        extra=extra)


def _check_rubric(task: str) -> None:
    """Warn when the simulator's milestones and the shipped rubric disagree (scores would differ)."""
    rubric = find_rubric(task)
    sim_ms = MILESTONES.get(task)
    if rubric is not None and sim_ms is not None and dict(sim_ms) != dict(rubric.milestones):
        log.warning("rubric %r (%s) differs from chi0.sim.MILESTONES[%r] = %s; reports score with the rubric",
                    rubric.name, rubric.origin, task, dict(sim_ms))
