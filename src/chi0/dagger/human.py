"""Standard DAgger with a human on a real robot: the policy drives, a key hands control to a teleop.

The deploy runtime drives `HumanInterventionRobot` as if it were the robot. Each control tick it
reads the operator's keys; while intervention is off it forwards the policy's action, while it is
on it forwards the teleoperation source's joint state instead (a leader arm read through the same
`Robot` protocol — Piper leader arms report their joints over CAN), and it records the frame with
`intervention` 0 or 1. The failure detector (`RobotSignals`: joint and gripper signals, or a Stage
Advantage estimator for progress) hands control to the human by itself when the policy is stuck.
Every command sent is limited to `max_delta` per tick relative to the command actually sent last,
so a hand-over in either direction ramps instead of jumping.

Operator events come from `chi0.dagger.events` (the keyboard, a foot pedal that types keys, or a
script): TAKEOVER toggles intervention, RESUME hands back, SAVE / FAIL save the episode as a success
or a failure with the crash-safe recorder, DISCARD drops it, QUIT stops after it. Episodes that
reach the step budget without an event are saved as failures.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chi0.dagger.detect import AdvantageFn, DetectorConfig, FailureDetector, RobotSignals
from chi0.dagger.events import Event, EventSource, KeyboardEvents
from chi0.dagger.recorder import EpisodeRecorder, features_from_observation
from chi0.keys import STATE_KEY
from chi0.utils import get_logger, summary_line, write_result

__all__ = ["HumanDaggerConfig", "HumanInterventionRobot", "check_teleop_matches", "collect_human"]

log = get_logger(__name__)

_OUTCOMES = {Event.SAVE: "success", Event.FAIL: "failure", Event.DISCARD: "discard"}


@dataclass(frozen=True)
class HumanDaggerConfig:
    episodes: int = 10
    max_steps: int = 3000
    """Control ticks per episode (60 s at 50 Hz); then it is saved as a failure."""
    prompt: str = ""
    max_delta: float = 0.05
    """Largest change of any joint per tick of a command actually sent (radians; grippers [0,1])."""
    auto_intervene: bool = True
    """Hand control to the human when the failure detector fires."""
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    image_dtype: str = "video"
    robot_type: str = "piper"

    def __post_init__(self) -> None:  # a HumanDaggerConfig that exists is a valid one (chi0.utils.config)
        if self.episodes < 1 or self.max_steps < 1:
            raise ValueError(f"human dagger: episodes and max_steps must be >= 1, got {self.episodes}, "
                             f"{self.max_steps}")
        if not self.max_delta > 0:
            raise ValueError(f"human dagger: max_delta must be > 0 radians per tick, got {self.max_delta}")


class HumanInterventionRobot:
    """The runtime's `Robot`: forwards the policy's actions, or the teleop's while intervention is on."""

    def __init__(self, robot: Any, teleop: Any, events: EventSource, recorder: EpisodeRecorder,
                 config: HumanDaggerConfig, detector: FailureDetector) -> None:
        self.robot, self.teleop, self.events, self.recorder = robot, teleop, events, recorder
        self.config = config
        self.detector = detector
        self.intervention = False
        self.outcome: str | None = None  # "success" | "failure" | "discard"
        self.quit = False
        self.interventions = 0
        self.detector_reasons: list[str] = []
        self.counts = {0: 0, 1: 0}
        self.steps = 0
        self._sent: np.ndarray | None = None
        self._obs_keys = [k for k in recorder.features if k.startswith("observation.")]

    @property
    def control_period(self) -> float:
        return float(self.robot.control_period)

    @property
    def action_limits(self) -> Any:
        return getattr(self.robot, "action_limits", None)

    @property
    def info(self) -> dict[str, Any]:
        return dict(getattr(self.robot, "info", {}) or {})

    @property
    def done(self) -> bool:
        # a robot that ends the episode itself (a faulted Piper: teach button, e-stop, lost bus) ends it here too
        return self.outcome is not None or self.steps >= self.config.max_steps or bool(getattr(self.robot, "done", False))

    def observe(self) -> dict[str, Any]:
        obs = dict(self.robot.observe())
        obs.setdefault("task", self.config.prompt)
        return obs

    def _handle_events(self) -> None:
        for event in self.events.poll():
            if event is Event.TAKEOVER:
                self._set_intervention(not self.intervention, "key")
            elif event is Event.RESUME:
                self._set_intervention(False, "key")
            elif event in _OUTCOMES:
                self.outcome = _OUTCOMES[event]
            elif event is Event.QUIT:
                self.quit = True
                print("dagger: quitting after this episode (mark it: success/failure/discard)", file=sys.stderr)

    def _set_intervention(self, on: bool, why: str) -> None:
        if on == self.intervention:
            return
        self.intervention = on
        if on:
            self.interventions += 1
        print(f"dagger: {'HUMAN' if on else 'POLICY'} in control ({why}) at tick {self.steps}", file=sys.stderr)

    def act(self, action: np.ndarray) -> None:
        if self.done:
            return
        self._handle_events()
        if self.done:
            return
        obs = self.observe()
        if self.intervention:
            command = np.asarray(self.teleop.observe()[STATE_KEY], dtype=np.float32)
        else:
            command = np.asarray(action, dtype=np.float32)
        if self._sent is not None:
            if not np.isfinite(command).all():
                command = self._sent
            command = np.clip(command, self._sent - self.config.max_delta, self._sent + self.config.max_delta)
        elif not np.isfinite(command).all():
            return
        label = int(self.intervention)
        frame = {k: obs[k] for k in self._obs_keys}
        frame.update(action=command, intervention=np.int64(label), task=self.config.prompt)
        self.recorder.add_frame(frame)
        self.robot.act(command)
        self._sent = command
        self.counts[label] += 1
        self.steps += 1
        if not self.intervention:
            reason = self.detector.update(obs, self.info)
            if reason is not None:
                self.detector_reasons.append(reason)
                self.detector.reset()
                if self.config.auto_intervene:
                    self._set_intervention(True, f"detector: {reason}")


def check_teleop_matches(robot: Any, teleop: Any) -> None:
    """Refuse, before any motion, a teleop whose joint count differs from the robot's action size.
    A robot that declares `action_dim` is checked before it is even enabled."""
    lead = np.asarray(teleop.observe()[STATE_KEY])
    need = getattr(robot, "action_dim", None)
    if need is None:
        need = int(np.asarray(robot.observe()[STATE_KEY]).shape[0])
    if lead.shape != (int(need),):
        raise ValueError(f"--teleop reports {lead.shape[0] if lead.ndim == 1 else lead.shape} joint values, the robot "
                         f"takes {need}-d actions; refusing to start")


def collect_human(out: str | os.PathLike[str], robot: Any, teleop: Any, policy: Any,
                  runner: Callable[[Any, Any, int], Any], config: HumanDaggerConfig | None = None, *,
                  events: EventSource | None = None, advantage_fn: AdvantageFn | None = None) -> dict[str, Any]:
    """Record `config.episodes` human-DAgger episodes on `robot` into the dataset at `out`.

    `runner(policy, robot, max_steps)` is the deploy runtime (wall clock); `teleop` any `Robot`
    whose `observation.state` is the command the human gives; `events` default to the keyboard
    (`KeyboardEvents`: space/t take over and hand back, r hands back, s success, f failure,
    d discard, q quit after the episode). Writes `<out>.dagger.json`.
    """
    cfg = config or HumanDaggerConfig()
    if not cfg.prompt:
        raise ValueError("prompt: give the task string the policy was trained with (--prompt); it is recorded "
                         "with every frame")
    out = Path(out)
    dim = getattr(robot, "action_dim", None)
    if dim is not None and int(policy.metadata.action_dim) != int(dim):
        raise ValueError(f"policy action_dim {policy.metadata.action_dim} does not match the robot's {dim}; "
                         "refusing to start")
    keyboard = None
    if events is None:
        keyboard = KeyboardEvents().__enter__()
        events = keyboard
    episodes: list[dict[str, Any]] = []
    try:
        teleop.reset()
        check_teleop_matches(robot, teleop)  # before robot.reset(): a mismatch never enables the arm
        first = robot.reset()
        action_dim = int(np.asarray(first[STATE_KEY]).shape[0]) if dim is None else int(dim)
        features = features_from_observation(first, action_dim, image_dtype=cfg.image_dtype)
        recorder = EpisodeRecorder(out, fps=round(1.0 / float(robot.control_period)), features=features,
                                   robot_type=cfg.robot_type)
        print("dagger: [space/t] take over / hand back  [r] hand back  [s] success  [f] failure  [d] discard  "
              "[q] quit after this episode", file=sys.stderr)
        for e in range(cfg.episodes):
            detector = FailureDetector(cfg.detector, advantage_fn=advantage_fn, signals=RobotSignals())
            view = HumanInterventionRobot(robot, teleop, events, recorder, cfg, detector)
            robot.reset()
            runner(policy, view, cfg.max_steps)
            outcome = view.outcome or "failure"
            ep = {"episode": e, "outcome": outcome, "frames": view.steps, "policy_frames": view.counts[0],
                  "human_frames": view.counts[1], "interventions": view.interventions,
                  "detector": view.detector_reasons, "timed_out": view.outcome is None}
            if outcome == "discard" or not recorder.frames_in_episode:
                recorder.discard()
                ep["saved"] = False
            else:
                recorder.save({"dagger_mode": "standard_human", "success": outcome == "success",
                               "interventions": view.interventions, "policy_frames": view.counts[0],
                               "expert_frames": view.counts[1]})
                ep["saved"] = True
            episodes.append(ep)
            print(summary_line("dagger.episode", **{k: v for k, v in ep.items() if k != "detector"}),
                  file=sys.stderr)
            if view.quit:
                break
    finally:
        if keyboard is not None:
            keyboard.__exit__(None, None, None)
        for r in (robot, teleop):
            if hasattr(r, "close"):
                r.close()
    saved = [ep for ep in episodes if ep["saved"]]
    result = {"out": str(out), "episodes": episodes, "episodes_saved": len(saved),
              "episodes_discarded": len(episodes) - len(saved),
              "frames": sum(ep["frames"] for ep in saved), "human_frames": sum(ep["human_frames"] for ep in saved),
              "successes": sum(ep["outcome"] == "success" for ep in saved),
              "config": {k: v for k, v in asdict(cfg).items()}}
    write_result(out.parent / f"{out.name}.dagger.json", "dagger.standard_human", result)
    print(summary_line("dagger.standard_human", saved=len(saved), discarded=result["episodes_discarded"],
                       frames=result["frames"], human_frames=result["human_frames"], out=str(out)))
    return result
