"""`chi0 deploy` as a library call: load a policy (checkpoint or ws:// server), drive a robot, report."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from chi0.deploy.buffers import make_buffer
from chi0.deploy.client import connect_waiting
from chi0.deploy.episode import (
    EpisodeConfig,
    RunResult,
    env_kwargs_for,
    policy_action_dim,
    robot_safety,
    run_episode,
)
from chi0.deploy.indicator import check_cfg_scale, resolve_indicator
from chi0.deploy.robot import SimRobot, make_robot
from chi0.deploy.runtime import AsyncRuntime
from chi0.deploy.ticks import TickProgress, default_out, env_step_limit
from chi0.policy import load_policy
from chi0.utils import get_logger, progress, summary_line, write_result

__all__ = ["DeployConfig", "load_any_policy", "run_deploy"]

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


@dataclass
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
    wait_for_server: float = 10.0
    """Seconds to wait for a ws:// policy server that is not answering yet when the run starts."""

    def episode(self) -> EpisodeConfig:
        """How each episode runs (the simulated clock reads `delay`; the wall clock ignores it)."""
        return EpisodeConfig(buffer=self.buffer, buffer_params=dict(self.buffer_params), delay=self.latency or 0,
                             max_steps=self.steps, indicator=self.indicator, max_delta=self.max_delta)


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
    extra_kw = {"cfg_scale": cfg.cfg_scale} if cfg.cfg_scale is not None else {}
    policy = load_any_policy(cfg.policy, api_key=api_key, obs_format=cfg.obs_format, seed=cfg.seed,
                             wait_s=cfg.wait_for_server, **extra_kw)
    indicator, note = resolve_indicator(policy, cfg.indicator)
    print(f"deploy: {note}", flush=True)
    episodes: list[dict[str, Any]] = []
    for e in range(cfg.episodes):
        kw = env_kwargs_for(policy) if cfg.robot.startswith("sim:") else {}
        if kw and cfg.steps is not None:
            kw["max_steps"] = cfg.steps  # the task's own limit would cut a longer run short
        robot = make_robot(cfg.robot, seed=cfg.seed + e, **kw)
        steps = cfg.steps if cfg.steps is not None else (env_step_limit(robot) or 400)
        bar = progress(total=steps, desc=f"deploy {cfg.robot} episode {e + 1}/{cfg.episodes}", unit="tick")
        try:
            robot.reset(seed=cfg.seed + e)
            res: RunResult
            ticking = TickProgress(robot, bar)
            if cfg.latency is not None:
                res = run_episode(policy, ticking, replace(cfg.episode(), max_steps=steps, indicator=indicator))
            else:
                safety = robot_safety(robot, policy_action_dim(policy), cfg.max_delta)
                buffer = make_buffer(cfg.buffer, **cfg.buffer_params)
                res = AsyncRuntime(policy, ticking, buffer, safety=safety, rate_hz=cfg.rate,
                                   inference_rate_hz=cfg.inference_rate, indicator=indicator,
                                   realtime_priority=cfg.realtime_priority).run(
                    max_steps=steps)
            episodes.append({"episode": e, "seed": cfg.seed + e, **res.summary()})
        finally:
            bar.close()
            if isinstance(robot, SimRobot):
                robot.close()
    if hasattr(policy, "close"):
        policy.close()
    result: dict[str, Any] = {
        "config": {k: v for k, v in asdict(cfg).items() if k != "api_key"},
        "clock": "simulated" if cfg.latency is not None else "wall",
        "indicator": indicator or "none",
        "episodes": episodes,
        "success_rate": float(np.mean([bool(ep.get("is_success", False)) for ep in episodes])),
        "mean_score": float(np.mean([float(ep.get("score", 0.0)) for ep in episodes])),
        "outage": outage_totals(episodes),
    }
    out = Path(cfg.out or default_out("deploy"))
    out.mkdir(parents=True, exist_ok=True)
    result["result_path"] = str(write_result(out / "deploy_result.json", "deploy", result))
    print(summary_line("deploy", buffer=cfg.buffer, clock=result["clock"], episodes=cfg.episodes,
                       indicator=result["indicator"], success_rate=result["success_rate"],
                       mean_score=result["mean_score"], **result["outage"], result=result["result_path"]))
    return result
