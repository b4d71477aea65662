"""Train-Deploy Alignment at run time: action buffers, the async control loop, the policy server.

`make_buffer(name, **params)` builds a buffer strategy; `run_episode(policy, robot, EpisodeConfig(...))`
runs one simulated-time episode (buffer + safety layer built from the config); `run_simulated` /
`AsyncRuntime` drive a `Robot` with a `Policy` through a given buffer (simulated or wall-clock time)
behind a `SafetyLayer`, sharing one per-tick step;
`PolicyServer` / `WebsocketPolicy` speak openpi's websocket protocol. See docs/deploy.md.
"""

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
    run_simulated,
    smoothness,
)
from chi0.deploy.policies import ReplayPolicy, TrajectoryPolicy
from chi0.deploy.robot import KinematicRobot, Robot, SimRobot, make_robot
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
    "ReplayPolicy",
    "Robot",
    "RunResult",
    "SafetyConfig",
    "SafetyLayer",
    "SimRobot",
    "SmoothingBuffer",
    "SmoothingRTCBuffer",
    "SyncBuffer",
    "TemporalEnsemblingBuffer",
    "TrajectoryPolicy",
    "crossfade_weights",
    "jitter_stats",
    "make_buffer",
    "make_robot",
    "robot_safety",
    "run_episode",
    "run_simulated",
    "smoothing_reference",
    "smoothness",
]
