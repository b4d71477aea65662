"""`chi0 deploy` as a library call: load a policy (checkpoint or ws:// server), drive a robot, report."""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from chi0.deploy.buffers import make_buffer
from chi0.deploy.episode import (
    EpisodeConfig,
    RunResult,
    env_kwargs_for,
    policy_action_dim,
    robot_safety,
    run_episode,
)
from chi0.deploy.indicator import check_cfg_scale, resolve_indicator
from chi0.deploy.robots.cameras import parse_camera_spec
from chi0.deploy.robots.robot import make_robot
from chi0.deploy.runtime import AsyncRuntime
from chi0.deploy.serve.client import connect_waiting
from chi0.deploy.serve.inference_process import (
    ON_DEATH,
    HoldOnLossBuffer,
    InferenceDied,
    ProcessPolicy,
    ProcessPolicyConfig,
)
from chi0.deploy.ticks import TickProgress, default_out, env_step_limit
from chi0.policy import load_policy
from chi0.utils import get_logger, progress, summary_line, write_result

__all__ = ["DeployConfig", "check_action_dim", "check_cameras", "load_any_policy", "load_wallclock_policy", "run_deploy"]

log = get_logger(__name__)


def load_any_policy(spec: str, *, api_key: str | None = None, obs_format: str = "lerobot",
                    seed: int | None = 0, wait_s: float = 0.0, **policy_kwargs: Any) -> Any:
    """`ws://HOST:PORT` → a `WebsocketPolicy` (waiting up to `wait_s` for the server to answer);
    anything else → a chi0 checkpoint folder via `load_policy`."""
    if spec.startswith(("ws://", "wss://")):
        return connect_waiting(spec, wait_s=wait_s, api_key=api_key, obs_format=obs_format)  # type: ignore[arg-type]
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"{path}: policy checkpoint folder not found (or pass ws://HOST:PORT)")

    return load_policy(path, seed=seed, **policy_kwargs)


@dataclass(frozen=True)
class DeployConfig:
    policy: str = ""
    robot: str = "sim:transfer_cube"
    buffer: str = "smoothing"
    buffer_params: dict[str, Any] = field(default_factory=dict)
    latency: int | None = None
    """Injected delay in control ticks → simulated time; None → wall-clock time at `rate`."""
    rate: float | None = None
    steps: int | None = None
    """Control ticks per episode; None: the simulated task's own limit (400 for other robots). A simulated
    task's limit is raised to `steps` when asked for more (never silently cut)."""
    episodes: int = 1
    seed: int = 0
    max_delta: float | None = 0.2
    api_key: str | None = None
    obs_format: str = "lerobot"
    indicator: str | None = None
    """positive | negative | none; None: positive for an advantage-conditioned checkpoint, else none."""
    cfg_scale: float | None = None
    """Classifier-free guidance weight β (checkpoints; None: plain conditioning)."""
    inference_rate: float | None = None
    realtime_priority: int | None = None
    out: str | None = None
    """Folder for deploy_result.json (None: runs/deploy/<time>)."""
    inference: str = "process"
    """Wall clock with a checkpoint folder: `process` (a child process, the default) or `thread`."""
    on_inference_death: str = "restart"
    """`restart` the inference process or `exit` the run when it dies (the robot holds either way)."""
    cameras: str | None = None
    """Real robots: `top=/dev/video0,wrist=fake` (see `chi0.deploy.robots.cameras`)."""
    prompt: str | None = None
    """Real robots: the task string the policy was trained with (sim robots know their task's)."""
    wait_for_server: float = 10.0
    """Seconds to wait for a ws:// policy server that is not answering yet when the run starts."""

    def __post_init__(self) -> None:  # a DeployConfig that exists is a valid one (chi0.utils.config)
        if self.inference not in ("process", "thread"):
            raise ValueError(f"inference: expected 'process' or 'thread', got {self.inference!r}")
        if self.on_inference_death not in ON_DEATH:
            raise ValueError(f"on_inference_death: expected one of {ON_DEATH}, got {self.on_inference_death!r}")

    def episode(self) -> EpisodeConfig:
        """How each episode runs (the simulated clock reads `delay`; the wall clock ignores it)."""
        return EpisodeConfig(buffer=self.buffer, buffer_params=dict(self.buffer_params), delay=self.latency or 0,
                             max_steps=self.steps, indicator=self.indicator, max_delta=self.max_delta)


def load_wallclock_policy(spec: str, *, inference: str = "process", on_death: str = "restart",
                          seed: int | None = 0, api_key: str | None = None, obs_format: str = "lerobot",
                          wait_s: float = 0.0, **policy_kwargs: Any) -> Any:
    """For a robot on the wall clock: a checkpoint folder in a child process (`inference="process"`)
    or in this process (`"thread"`); a ws:// server through the client. `policy_kwargs` go to
    `load_policy` (e.g. `cfg_scale`)."""
    if inference not in ("process", "thread"):
        raise ValueError(f"inference: expected 'process' or 'thread', got {inference!r}")
    if inference == "process" and not spec.startswith(("ws://", "wss://")):
        if not Path(spec).exists():
            raise FileNotFoundError(f"{spec}: policy checkpoint folder not found (or pass ws://HOST:PORT)")
        return ProcessPolicy(ProcessPolicyConfig(checkpoint=spec, seed=seed, on_death=on_death,
                                                 policy_kwargs=dict(policy_kwargs)))
    return load_any_policy(spec, api_key=api_key, obs_format=obs_format, seed=seed, wait_s=wait_s, **policy_kwargs)


def _load_policy(cfg: DeployConfig, api_key: str | None) -> Any:
    """In-process for simulated time (deterministic); `load_wallclock_policy` on the wall clock."""
    extra_kw = {"cfg_scale": cfg.cfg_scale} if cfg.cfg_scale is not None else {}
    if cfg.latency is not None:
        return load_any_policy(cfg.policy, api_key=api_key, obs_format=cfg.obs_format, seed=cfg.seed,
                               wait_s=cfg.wait_for_server, **extra_kw)
    return load_wallclock_policy(cfg.policy, inference=cfg.inference, on_death=cfg.on_inference_death,
                                 seed=cfg.seed, api_key=api_key, obs_format=cfg.obs_format,
                                 wait_s=cfg.wait_for_server, **extra_kw)


def check_action_dim(robot: Any, policy: Any) -> None:
    """Refuse, before any motion, a policy whose actions do not fit the robot."""
    robot_dim = getattr(robot, "action_dim", None)
    policy_dim = policy.metadata.action_dim
    if robot_dim is not None and policy_dim and int(robot_dim) != int(policy_dim):
        raise ValueError(f"policy action_dim {policy_dim} does not match the robot's {robot_dim} "
                         f"({type(robot).__name__}); refusing to move")


def check_cameras(robot: Any, policy: Any) -> None:
    """Refuse, before any motion, a robot whose cameras do not carry the names the policy was trained on."""
    have = getattr(robot, "camera_names", None)
    want = tuple(getattr(getattr(policy, "metadata", None), "cameras", ()) or ())
    if have is None or not want:
        return
    missing = [c for c in want if c not in have]
    if missing:
        raise ValueError(f"--camera: the policy was trained with cameras {list(want)}; missing "
                         f"{', '.join(f'observation.images.{c}' for c in missing)} (given: {list(have) or 'none'})")


OUTAGE_KEYS = ("held_ticks", "failures", "outages", "reconnects", "dropped_chunks")
"""Per-episode counters summed into the job's `outage` totals (summary line and JSON)."""


def outage_totals(episodes: list[dict[str, Any]]) -> dict[str, int]:
    """What the policy's unavailability cost over the run: held ticks, failed requests, outages,
    reconnects and dropped chunks, summed over episodes."""
    return {k: int(sum(int(ep.get(k, 0) or 0) for ep in episodes)) for k in OUTAGE_KEYS}


def run_deploy(cfg: DeployConfig) -> dict[str, Any]:
    """Run `cfg.episodes` episodes and return (and optionally write) the result summary."""
    api_key = cfg.api_key or os.environ.get("CHI0_API_KEY")
    check_cfg_scale(cfg.policy, cfg.cfg_scale)
    cameras = parse_camera_spec(cfg.cameras)
    policy = _load_policy(cfg, api_key)
    indicator, note = resolve_indicator(policy, cfg.indicator)
    print(f"deploy: {note}", flush=True)
    episodes: list[dict[str, Any]] = []
    stopped: str | None = None
    # a simulated robot is rebuilt per episode (its seed); a real one is one connection for the whole
    # run: between episodes its arms hold their pose instead of being stopped and re-enabled
    persistent = not cfg.robot.startswith(("sim:", "kinematic:"))
    robot: Any = None
    try:
        for e in range(cfg.episodes):
            kw = env_kwargs_for(policy) if cfg.robot.startswith("sim:") else {}
            if kw and cfg.steps is not None:
                kw["max_steps"] = cfg.steps  # the task's own limit would cut a longer run short
            if cameras:
                kw["cameras"] = cameras
            if cfg.prompt:
                kw["prompt"] = cfg.prompt
            if robot is None:
                robot = make_robot(cfg.robot, seed=cfg.seed + e, **kw)
            steps = cfg.steps if cfg.steps is not None else (env_step_limit(robot) or 400)
            bar = progress(total=steps, desc=f"deploy {cfg.robot} episode {e + 1}/{cfg.episodes}", unit="tick")
            try:
                check_action_dim(robot, policy)
                check_cameras(robot, policy)
                robot.reset(seed=cfg.seed + e)
                res: RunResult
                ticking = TickProgress(robot, bar)
                if cfg.latency is not None:
                    res = run_episode(policy, ticking, replace(cfg.episode(), max_steps=steps, indicator=indicator))
                else:
                    safety = robot_safety(robot, policy_action_dim(policy), cfg.max_delta)
                    buffer: Any = make_buffer(cfg.buffer, **cfg.buffer_params)
                    if hasattr(policy, "lost"):
                        buffer = HoldOnLossBuffer(buffer, policy.lost)
                    try:
                        res = AsyncRuntime(policy, ticking, buffer, safety=safety, rate_hz=cfg.rate,
                                           inference_rate_hz=cfg.inference_rate, indicator=indicator,
                                           realtime_priority=cfg.realtime_priority).run(
                            max_steps=steps)
                    except RuntimeError as exc:
                        if not isinstance(exc.__cause__, InferenceDied):
                            raise
                        stopped = str(exc.__cause__)
                        print(f"deploy: {stopped}", file=sys.stderr)
                        break
                driver = {k: res.info[k] for k in ("stale_ticks", "clamped", "rate_limited", "send_errors", "stopped")
                          if k in res.info}  # real-robot drivers
                episodes.append({"episode": e, "seed": cfg.seed + e, **res.summary(), **driver})
                if res.info.get("stopped"):  # the driver ended the episode: a fault, a lost bus or camera
                    stopped = str(res.info["stopped"])
                    print(f"deploy: episode {e + 1} stopped by the robot: {stopped}", file=sys.stderr)
                    break
            finally:
                bar.close()
                if not persistent and hasattr(robot, "close"):
                    robot.close()
                if not persistent:
                    robot = None
            if persistent and hasattr(robot, "end_episode") and e + 1 < cfg.episodes:
                robot.end_episode()
    finally:
        try:
            if persistent and robot is not None and hasattr(robot, "close"):
                robot.close()  # a real robot's stop sequence: park, damp, disable
        finally:
            if hasattr(policy, "close"):
                policy.close()
    result: dict[str, Any] = {
        "config": {k: v for k, v in asdict(cfg).items() if k != "api_key"},
        **({"robot_stop": robot.stop_report} if getattr(robot, "stop_report", None) else {}),
        "clock": "simulated" if cfg.latency is not None else "wall",
        "indicator": indicator or "none",
        "inference": ("child_process" if hasattr(policy, "lost") else
                      "server" if cfg.policy.startswith(("ws://", "wss://")) else "in_process"),
        "stopped": stopped,
        "episodes": episodes,
        "success_rate": float(np.mean([bool(ep.get("is_success", False)) for ep in episodes])) if episodes else 0.0,
        "mean_score": float(np.mean([float(ep.get("score", 0.0)) for ep in episodes])) if episodes else 0.0,
        "outage": outage_totals(episodes),
    }
    out = Path(cfg.out or default_out("deploy"))
    out.mkdir(parents=True, exist_ok=True)
    result["result_path"] = str(write_result(out / "deploy_result.json", "deploy", result))
    print(summary_line("deploy", buffer=cfg.buffer, clock=result["clock"], episodes=cfg.episodes,
                       indicator=result["indicator"], success_rate=result["success_rate"],
                       mean_score=result["mean_score"], **result["outage"], result=result["result_path"]))
    return result
