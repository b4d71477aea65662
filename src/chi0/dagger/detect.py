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
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

AdvantageFn = Callable[[Mapping[str, Any], Mapping[str, Any]], float]


@dataclass
class DetectorConfig:
    """`patience`: ticks without progress before interrupting (reference: "> 10 steps"; a sim tick is
    20 ms, so the default is 2.5 s); `max_failed_grasps`: reference "> 10" consecutive failures."""

    patience: int = 125
    max_failed_grasps: int = 10
    min_advance: float = 1e-3
    advantage_every: int = 5
    """Ticks between estimator calls (it is a network; the milestone signal is read every tick)."""


def progress_signal(info: Mapping[str, Any]) -> float:
    """Milestone credit (0–100) plus the stage index: rises whenever the task moves on, never with
    time alone (the online `stage_progress` is partly a clock, so it is not used)."""
    return float(info.get("score", 0.0) or 0.0) + float(info.get("stage", 0) or 0)


class FailureDetector:
    """Feed it every tick with `update(obs, info)`; it returns the reason once it fires, else None."""

    def __init__(self, config: DetectorConfig | None = None, advantage_fn: AdvantageFn | None = None) -> None:
        self.config = config or DetectorConfig()
        if self.config.patience < 1:
            raise ValueError(f"patience must be >= 1 tick, got {self.config.patience}")
        self.advantage_fn = advantage_fn
        self.reset()

    def reset(self) -> None:
        self.ticks = 0
        self.best = float("-inf")
        self.since_progress = 0
        self.retries_at_progress: int | None = None
        self.failed_grasps = 0
        self.reason: str | None = None
        self._history: deque[Mapping[str, Any]] = deque(maxlen=self.config.patience + 1)

    def update(self, observation: Mapping[str, Any], info: Mapping[str, Any]) -> str | None:
        if self.reason is not None:
            return self.reason
        cfg = self.config
        self.ticks += 1
        retries = int(info.get("retries", 0) or 0)
        signal = progress_signal(info)
        if signal > self.best + cfg.min_advance:
            self.best = signal
            self.since_progress = 0
            self.retries_at_progress = retries
        else:
            self.since_progress += 1
        if self.retries_at_progress is None:
            self.retries_at_progress = retries
        self.failed_grasps = retries - self.retries_at_progress
        if self.failed_grasps > cfg.max_failed_grasps:
            self.reason = "failed_grasps"
        elif self.advantage_fn is not None:
            self._history.append(observation)
            if len(self._history) > cfg.patience and self.ticks % max(1, cfg.advantage_every) == 0:
                advance = float(self.advantage_fn(self._history[0], self._history[-1]))
                if advance < cfg.min_advance:
                    self.reason = "no_progress"
        elif self.since_progress >= cfg.patience:
            self.reason = "no_progress"
        return self.reason
