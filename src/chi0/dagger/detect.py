"""Failure detectors that decide when standard DAgger interrupts the policy.

The reference protocol interrupts after more than 10 consecutive failed grasps, or more than 10
steps of repetitive motion without progress. chi0 makes both measurable:

* **no progress** — the task's progress signal has not risen for `patience` control ticks. The
  signal is the simulator's milestone credit (`info["score"]`, 0–100) plus its stage index
  (`info["stage"]`; not `stage_progress`, which grows with time spent in a stage), or, when given, a Stage Advantage estimator: a callable
  `advantage_fn(obs_then, obs_now) -> float` predicting the progress made between two
  observations; no progress = it predicts less than `min_advance` over the last `patience` ticks.
  (The dagger pillar takes any callable so it never imports the advantage pillar.)
* **failed grasps** — `info["retries"]` counts grasps attempted again after a miss or a drop; K
  more retries without any progress in between fire the detector.

Where the signals come from is a `Signals` object, so the same detector runs on a real robot:
`SimSignals` (the default) reads the simulator's `info` as above; `RobotSignals` needs only
`observation.state` — a failed grasp is a gripper that closes (almost) fully, on nothing, and no
progress is an arm whose joints got nowhere (net displacement below `min_net_motion`) over
`patience` ticks, stuck or oscillating in place, unless an advantage estimator judges progress.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from chi0.keys import STATE_KEY

AdvantageFn = Callable[[Mapping[str, Any], Mapping[str, Any]], float]


@dataclass(frozen=True)
class DetectorConfig:
    """`patience`: ticks without progress before interrupting (reference: "> 10 steps"; a sim tick is
    20 ms, so the default is 2.5 s); `max_failed_grasps`: reference "> 10" consecutive failures."""

    patience: int = 125
    max_failed_grasps: int = 10
    min_advance: float = 1e-3
    advantage_every: int = 5
    """Ticks between estimator calls (it is a network; the milestone signal is read every tick)."""
    min_net_motion: float = 0.05
    """Robot signals without an estimator: less net joint displacement (L2, radians) than this over
    `patience` ticks is no progress."""

    def __post_init__(self) -> None:  # a DetectorConfig that exists is a valid one (chi0.utils.config)
        if self.patience < 1 or self.max_failed_grasps < 1 or self.advantage_every < 1:
            raise ValueError(f"detector: patience, max_failed_grasps and advantage_every must be >= 1, got "
                             f"{self.patience}, {self.max_failed_grasps}, {self.advantage_every}")


@dataclass
class SignalReading:
    """One tick of failure signals: `progress` rises when the task moves on (None: not observable,
    the detector then watches joint motion); `failed_grasps` counts failed grasps in a row."""

    progress: float | None
    failed_grasps: int


class Signals(Protocol):
    def reset(self) -> None: ...

    def read(self, observation: Mapping[str, Any], info: Mapping[str, Any]) -> SignalReading: ...


class SimSignals:
    """The simulator's milestone score + stage (`progress_signal`) and its retry counter: retries since
    the progress signal last rose are the failed grasps in a row."""

    def __init__(self, min_advance: float = 1e-3) -> None:
        self.min_advance = min_advance
        self.reset()

    def reset(self) -> None:
        self.best = float("-inf")
        self.retries_at_progress: int | None = None

    def read(self, observation: Mapping[str, Any], info: Mapping[str, Any]) -> SignalReading:
        retries = int(info.get("retries", 0) or 0)
        signal = progress_signal(info)
        if signal > self.best + self.min_advance or self.retries_at_progress is None:
            self.best = max(self.best, signal)
            self.retries_at_progress = retries
        return SignalReading(signal, retries - self.retries_at_progress)


@dataclass
class RobotSignals:
    """Failure signals from `observation.state` alone (a real robot has no score or retry counter).

    A grasp starts when a gripper's opening falls below `closed_below`; it failed when the gripper
    then closes below `empty_below` (the fingers met: nothing in between), and held something when
    it stays between the two for `hold_ticks`, which ends a run of failures. Openings are chi0's
    [0, 1]; `grippers` are the state indices of the gripper openings (dual-arm layout: 6 and 13).
    """

    grippers: tuple[int, ...] = (6, 13)
    closed_below: float = 0.3
    empty_below: float = 0.05
    hold_ticks: int = 10

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._grasping = [False] * len(self.grippers)
        self._open = [False] * len(self.grippers)  # seen open since the last grasp ended
        self._held = [0] * len(self.grippers)
        self.failed_in_a_row = 0

    def read(self, observation: Mapping[str, Any], info: Mapping[str, Any]) -> SignalReading:
        state = np.asarray(observation[STATE_KEY], dtype=np.float64)
        for i, g in enumerate(self.grippers):
            opening = float(state[g])
            if not self._grasping[i]:
                if opening >= self.closed_below:
                    self._open[i] = True
                elif self._open[i]:  # closing after being open: a grasp attempt
                    self._grasping[i], self._open[i], self._held[i] = True, False, 0
                continue
            if opening >= self.closed_below:  # released (after holding, or reopened to try again)
                self._grasping[i], self._open[i] = False, True
            elif opening < self.empty_below:
                self.failed_in_a_row += 1
                self._grasping[i] = False  # counted once; a new attempt needs the gripper to reopen
            else:
                self._held[i] += 1
                if self._held[i] == self.hold_ticks:
                    self.failed_in_a_row = 0
        return SignalReading(None, self.failed_in_a_row)


def progress_signal(info: Mapping[str, Any]) -> float:
    """Milestone credit (0–100) plus the stage index: rises whenever the task moves on, never with
    time alone (the online `stage_progress` is partly a clock, so it is not used)."""
    return float(info.get("score", 0.0) or 0.0) + float(info.get("stage", 0) or 0)


class FailureDetector:
    """Feed it every tick with `update(obs, info)`; it returns the reason once it fires, else None."""

    def __init__(self, config: DetectorConfig | None = None, advantage_fn: AdvantageFn | None = None,
                 signals: Signals | None = None) -> None:
        self.config = config or DetectorConfig()
        if self.config.patience < 1:
            raise ValueError(f"patience must be >= 1 tick, got {self.config.patience}")
        self.advantage_fn = advantage_fn
        self.signals = signals if signals is not None else SimSignals(self.config.min_advance)
        self.reset()

    def reset(self) -> None:
        self.ticks = 0
        self.best = float("-inf")
        self.since_progress = 0
        self.failed_grasps = 0
        self.reason: str | None = None
        self.signals.reset()
        self._history: deque[Mapping[str, Any]] = deque(maxlen=self.config.patience + 1)

    def update(self, observation: Mapping[str, Any], info: Mapping[str, Any]) -> str | None:
        if self.reason is not None:
            return self.reason
        cfg = self.config
        self.ticks += 1
        reading = self.signals.read(observation, info)
        self.failed_grasps = reading.failed_grasps
        if reading.progress is not None and reading.progress > self.best + cfg.min_advance:
            self.best = reading.progress
            self.since_progress = 0
        else:
            self.since_progress += 1
        if self.advantage_fn is not None or reading.progress is None:
            self._history.append(observation)
        if self.failed_grasps > cfg.max_failed_grasps:
            self.reason = "failed_grasps"
        elif self.advantage_fn is not None:
            if len(self._history) > cfg.patience and self.ticks % max(1, cfg.advantage_every) == 0:
                advance = float(self.advantage_fn(self._history[0], self._history[-1]))
                if advance < cfg.min_advance:
                    self.reason = "no_progress"
        elif reading.progress is None:
            if len(self._history) > cfg.patience:
                then = np.asarray(self._history[0][STATE_KEY], dtype=np.float64)
                now = np.asarray(self._history[-1][STATE_KEY], dtype=np.float64)
                if float(np.linalg.norm(now - then)) < cfg.min_net_motion:
                    self.reason = "no_progress"
        elif self.since_progress >= cfg.patience:
            self.reason = "no_progress"
        return self.reason
