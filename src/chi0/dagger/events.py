"""Human-in-the-loop DAgger on a real robot: operator events drive the same crash-safe recorder.

The reference release drives its ROS scripts from a keyboard: the operator watches the policy,
pauses it when it fails, takes over by tele-operation, then saves or discards the episode and
resumes. `InterventionSession` is that loop as a small state machine, independent of where the
events come from (a keyboard, a USB foot pedal — which presents itself as a keyboard — or a script
in tests) and of how actions are produced (any `obs -> action` callables for policy and teleop).

States and events::

    POLICY --pause--> PAUSED --takeover--> HUMAN --save/discard--> IDLE --resume--> POLICY
    POLICY --takeover--> HUMAN          PAUSED --resume--> POLICY    any --quit--> (saves nothing)

Frames are recorded while the policy acts (`intervention = 0`) and while the human acts
(`intervention = 1`); nothing is recorded while paused or idle (the robot holds its pose).
`save` makes the episode durable before the next one can start.
"""

from __future__ import annotations

import enum
import os
import select
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from chi0.dagger.recorder import EpisodeRecorder
from chi0.keys import STATE_KEY
from chi0.utils import get_logger

log = get_logger(__name__)

Actor = Callable[[Mapping[str, Any]], np.ndarray]


class Event(enum.Enum):
    PAUSE = "pause"
    TAKEOVER = "takeover"
    SAVE = "save"
    DISCARD = "discard"
    RESUME = "resume"
    QUIT = "quit"
    FAIL = "fail"
    """Save the episode marked as a failure (`success: false`)."""


class State(enum.Enum):
    POLICY = "policy"
    PAUSED = "paused"
    HUMAN = "human"
    IDLE = "idle"
    STOPPED = "stopped"


DEFAULT_KEYMAP: dict[str, Event] = {"p": Event.PAUSE, "t": Event.TAKEOVER, " ": Event.TAKEOVER,
                                    "s": Event.SAVE, "f": Event.FAIL, "d": Event.DISCARD, "r": Event.RESUME,
                                    "q": Event.QUIT}
"""Keys of the default keyboard layout. A three-button foot pedal is usually programmed to send
keys; map its keys here (e.g. {"a": TAKEOVER, "b": SAVE, "c": RESUME})."""


class EventSource(Protocol):
    def poll(self) -> list[Event]:
        """Events that arrived since the last call (never blocks)."""
        ...


class ScriptedEvents:
    """Events at given control ticks, e.g. `{40: Event.PAUSE, 45: Event.TAKEOVER}` (tests, replays)."""

    def __init__(self, schedule: Mapping[int, Event | Iterable[Event]]) -> None:
        self.schedule = {int(t): ([e] if isinstance(e, Event) else list(e)) for t, e in schedule.items()}
        self.tick = 0

    def poll(self) -> list[Event]:
        out = self.schedule.get(self.tick, [])
        self.tick += 1
        return list(out)


def termios_error() -> type[Exception]:
    try:
        import termios

        return termios.error
    except ImportError:  # not POSIX
        return OSError


class KeyboardEvents:
    """Non-blocking single-key events from a terminal (or a pedal that types keys).

    Puts the terminal in cbreak mode while open (use as a context manager) so keys arrive without
    Enter; keys not in `keymap` are ignored.
    """

    def __init__(self, keymap: Mapping[str, Event] | None = None, stream: Any = None) -> None:
        self.keymap = dict(keymap or DEFAULT_KEYMAP)
        self.stream = stream or sys.stdin
        self._saved: Any = None

    def __enter__(self) -> KeyboardEvents:
        try:
            import termios
            import tty

            fd = self.stream.fileno()
            self._saved = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        except (ImportError, OSError, ValueError, AttributeError, termios_error()):
            self._saved = None  # not a terminal (a pipe): read lines as they come
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._saved)

    def poll(self) -> list[Event]:
        events = []
        while select.select([self.stream], [], [], 0)[0]:
            ch = os.read(self.stream.fileno(), 1).decode(errors="ignore")
            if not ch:
                break
            if ch in self.keymap:
                events.append(self.keymap[ch])
        return events


@dataclass
class SessionStats:
    ticks: int = 0
    saved: int = 0
    discarded: int = 0
    policy_frames: int = 0
    human_frames: int = 0
    log: list[tuple[int, str, str]] = field(default_factory=list)  # (tick, event, new state)


class InterventionSession:
    """Runs policy and human turns on a robot (`observe()`, `act(action)`) from operator events."""

    def __init__(self, robot: Any, recorder: EpisodeRecorder, events: EventSource, *, policy: Actor,
                 teleop: Actor, task: str, hold: Callable[[Mapping[str, Any]], np.ndarray] | None = None,
                 episode_info: Callable[[], dict[str, Any]] | None = None) -> None:
        self.robot = robot
        self.recorder = recorder
        self.events = events
        self.policy = policy
        self.teleop = teleop
        self.task = task
        self.hold = hold or (lambda obs: np.asarray(obs[STATE_KEY], dtype=np.float32))
        self.episode_info = episode_info
        self.state = State.POLICY
        self.stats = SessionStats()
        self._keys = [k for k in recorder.features if k.startswith("observation.")]

    # ------------------------------------------------------------------ events
    def handle(self, event: Event) -> None:
        s = self.state
        if event is Event.QUIT:
            if self.recorder.frames_in_episode:
                log.warning("quit: discarding the unsaved episode (%d frames)", self.recorder.frames_in_episode)
                self.recorder.discard()
            self.state = State.STOPPED
        elif event is Event.PAUSE and s is State.POLICY:
            self.state = State.PAUSED
        elif event is Event.TAKEOVER and s in (State.POLICY, State.PAUSED):
            self.state = State.HUMAN
        elif event in (Event.SAVE, Event.FAIL) and s in (State.POLICY, State.PAUSED, State.HUMAN):
            info = self.episode_info() if self.episode_info else {}
            if event is Event.FAIL:
                info = {**info, "success": False}
            if self.recorder.save({"operator": event.value, **info}):
                self.stats.saved += 1
            self.state = State.IDLE
        elif event is Event.DISCARD and s in (State.POLICY, State.PAUSED, State.HUMAN):
            if self.recorder.discard():
                self.stats.discarded += 1
            self.state = State.IDLE
        elif event is Event.RESUME and s in (State.PAUSED, State.IDLE):
            self.state = State.POLICY
        else:
            log.info("event %s ignored in state %s", event.value, s.value)
            return
        self.stats.log.append((self.stats.ticks, event.value, self.state.value))

    # ------------------------------------------------------------------ loop
    def step(self) -> State:
        """One control tick: apply pending events, then act (and record) per the current state."""
        for event in self.events.poll():
            self.handle(event)
        if self.state is State.STOPPED:
            return self.state
        obs = self.robot.observe()
        if self.state in (State.POLICY, State.HUMAN):
            human = self.state is State.HUMAN
            action = np.asarray((self.teleop if human else self.policy)(obs), dtype=np.float32)
            frame = {k: obs[k] for k in self._keys}
            frame.update(action=action, intervention=np.int64(int(human)), task=self.task)
            self.recorder.add_frame(frame)
            if human:
                self.stats.human_frames += 1
            else:
                self.stats.policy_frames += 1
        else:
            action = self.hold(obs)
        self.robot.act(action)
        self.stats.ticks += 1
        return self.state

    def run(self, max_ticks: int) -> SessionStats:
        for _ in range(max_ticks):
            if self.step() is State.STOPPED:
                break
        return self.stats
