"""Train-Deploy Alignment at run time, in three parts the tree shows:

- execution (this folder): action buffers (`make_buffer(name, **params)`), the episode
  (`run_episode(policy, robot, EpisodeConfig(...))`: one simulated-time episode, buffer + safety layer
  built from the config; `run_lockstep`: the same episode N-wide with one policy call per tick),
  `run_simulated` / `AsyncRuntime` (a `Robot` driven through a given buffer in simulated or
  wall-clock time behind a `SafetyLayer`, sharing one per-tick step), progress over ticks;
- transport (`deploy/serve/`): `PolicyServer` / `WebsocketPolicy` speak openpi's websocket
  protocol over the codec, and the wall-clock inference child process;
- hardware (`deploy/robots/`): the `Robot` protocol, `make_robot`, the Piper driver and cameras.

`jobs.py` composes them into `chi0 deploy`. The simulated robot is `chi0.sim.SimRobot` (also
importable from here, loaded on use: the `[sim]` extra is optional). See docs/deploy.md.
"""

from typing import Any

from chi0.deploy.buffers import (
    AGGREGATE_FNS,
    BUFFERS,
    ActionBuffer,
    AggregateBuffer,
    NaiveAsyncBuffer,
    RTCBuffer,
    SmoothingBuffer,
    SmoothingRTCBuffer,
    SyncBuffer,
    TemporalEnsemblingBuffer,
    crossfade_weights,
    make_buffer,
    smoothing_reference,
)
from chi0.deploy.episode import (
    EpisodeConfig,
    LatencyEstimator,
    PolicyUnavailable,
    RunResult,
    jitter_stats,
    robot_safety,
    run_episode,
    run_lockstep,
    run_simulated,
    smoothness,
)
from chi0.deploy.robots.robot import KinematicRobot, Robot, make_robot
from chi0.deploy.runtime import AsyncRuntime
from chi0.deploy.safety import SafetyConfig, SafetyLayer

__all__ = [
    "AGGREGATE_FNS",
    "BUFFERS",
    "ActionBuffer",
    "AggregateBuffer",
    "AsyncRuntime",
    "EpisodeConfig",
    "KinematicRobot",
    "LatencyEstimator",
    "NaiveAsyncBuffer",
    "PolicyUnavailable",
    "RTCBuffer",
    "Robot",
    "RunResult",
    "SafetyConfig",
    "SafetyLayer",
    "SmoothingBuffer",
    "SmoothingRTCBuffer",
    "SyncBuffer",
    "TemporalEnsemblingBuffer",
    "crossfade_weights",
    "jitter_stats",
    "make_buffer",
    "make_robot",
    "robot_safety",
    "run_episode",
    "run_lockstep",
    "run_simulated",
    "smoothing_reference",
    "smoothness",
]


def __getattr__(name: str) -> Any:
    """`chi0.deploy.SimRobot` is `chi0.sim.SimRobot`, imported on first use (optional [sim] extra)."""
    if name == "SimRobot":
        from chi0.sim.robot import SimRobot  # optional [sim] extra: real-robot deploys need no MuJoCo

        return SimRobot
    raise AttributeError(f"module 'chi0.deploy' has no attribute {name!r}")
