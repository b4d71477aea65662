"""The `Robot` protocol the control loop drives, a physics-free robot for dry runs, and `make_robot`.

A real robot driver (ROS bridge, Piper/ARX SDK) only has to provide `observe()`, `act(action)` and
`control_period`; everything above it — buffers, safety, the inference worker — is shared. The
simulated robot over the benchmark env is `chi0.sim.robot.SimRobot` (the one sim adapter, which
DAgger and eval's env workers share; loaded on use, as the `[sim]` extra is optional).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from chi0.deploy.robots.piper import PiperRobot, parse_piper_spec
from chi0.keys import STATE_KEY

__all__ = ["KinematicRobot", "Robot", "make_robot"]


@runtime_checkable
class Robot(Protocol):
    """What the control loop needs from a robot."""

    @property
    def control_period(self) -> float:
        """Seconds between control ticks (1 / control rate)."""
        ...

    def observe(self) -> dict[str, Any]:
        """The current observation in LeRobot keys (`observation.state`, `observation.images.<cam>`, `task`)."""
        ...

    def act(self, action: np.ndarray) -> None:
        """Command one float32 `[A]` action (absolute joint targets)."""
        ...

    # Optional, read with getattr by the jobs: `done` (True ends the episode: a driver sets it on a
    # fault, with the reason in `info["stopped"]`), `end_episode()` (between episodes of one run: a
    # real robot stays connected and holds its pose) and `close()` (a real robot's stop sequence).


class KinematicRobot:
    """A robot with perfect position control and no physics: the state is the last commanded action.

    For dry runs of a policy server, the jitter benchmark and tests that check the loop, not the
    task. Observations carry `step` (ticks executed) so trajectory-indexed policies know the time.
    """

    def __init__(self, initial_state: Any, *, control_rate_hz: float = 50.0, task: str = "") -> None:
        self.seed = 0
        self.initial_state = np.asarray(initial_state, dtype=np.float32).copy()
        self.state = self.initial_state.copy()
        self._period = 1.0 / float(control_rate_hz)
        self.task = task
        self.steps = 0
        self.info: dict[str, Any] = {}
        self.done = False

    @property
    def control_period(self) -> float:
        return self._period

    def observe(self) -> dict[str, Any]:
        return {STATE_KEY: self.state.copy(), "step": self.steps, "task": self.task}

    def act(self, action: np.ndarray) -> None:
        self.state = np.asarray(action, dtype=np.float32).copy()
        self.steps += 1

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> dict[str, Any]:
        self.steps = 0
        self.state = self.initial_state.copy()
        return self.observe()


def make_robot(spec: str, **kwargs: Any) -> Any:
    """`sim:<task>` → a `SimRobot`; `kinematic:<action_dim>` → a `KinematicRobot` at zero (dry runs of a
    policy server without MuJoCo); `piper:left=CAN,right=CAN` → a `PiperRobot` (not yet connected:
    `reset()` enables it; `cameras={name: device}` adds cameras). Other drivers implement `Robot` directly."""
    kind, _, name = spec.partition(":")
    if kind == "sim" and name:
        from chi0.sim.robot import SimRobot  # optional [sim] extra: real robots need no benchmark

        return SimRobot(name, **kwargs)
    if kind == "kinematic" and name.isdigit():
        return KinematicRobot(np.zeros(int(name), np.float32), control_rate_hz=kwargs.get("control_rate_hz") or 50.0)
    if kind == "piper":
        return PiperRobot(parse_piper_spec(name, control_rate_hz=kwargs.get("control_rate_hz"),
                                           cameras=kwargs.get("cameras") or None, task=kwargs.get("prompt")))
    raise ValueError(f"robot: expected 'sim:<task>' (e.g. sim:transfer_cube), 'kinematic:<dim>' or "
                     f"'piper:left=CAN,right=CAN', got {spec!r}")
