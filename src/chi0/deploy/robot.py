"""The `Robot` protocol the control loop drives, and the simulated robot over the benchmark env.

A real robot driver (ROS bridge, Piper/ARX SDK) only has to provide `observe()`, `act(action)` and
`control_period`; everything above it — buffers, safety, the inference worker — is shared.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from chi0.deploy.robots.piper import PiperRobot, parse_piper_spec
from chi0.keys import STATE_KEY
from chi0.utils.spaces import action_bounds

__all__ = ["KinematicRobot", "Robot", "SimRobot", "make_robot"]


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


def _default_prompt(task: str) -> str:
    """The prompt the benchmark's datasets are recorded with (policies are conditioned on it)."""
    try:
        from chi0.sim.collect import TASK_PROMPTS  # optional [sim] extra: real robots need no benchmark
    except ImportError:
        return task
    return TASK_PROMPTS.get(task, task)


class SimRobot:
    """A `Robot` over `chi0.sim.make_env`: `act` steps the simulation one control tick.

    It also keeps what the evidence runner needs: the last `info` (success, score, retries), the
    reward and whether the episode ended.
    """

    def __init__(
        self,
        task: str = "transfer_cube",
        *,
        env: Any | None = None,
        seed: int | None = 0,
        control_rate_hz: float | None = None,
        prompt: str | None = None,
        **env_kwargs: Any,
    ) -> None:
        if env is None:
            from chi0.sim import make_env  # optional [sim] extra (as above)

            env = make_env(task, seed=seed, **env_kwargs)
        self.env = env
        self.task = task
        self.prompt = prompt or _default_prompt(task)
        self.seed = seed
        fps = control_rate_hz or float(getattr(env, "metadata", {}).get("render_fps", 50) or 50)
        self._period = 1.0 / fps
        self.steps = 0
        self.info: dict[str, Any] = {}
        self.terminated = False
        self.truncated = False
        self.reward = 0.0
        self._obs: dict[str, Any] | None = None

    @property
    def control_period(self) -> float:
        return self._period

    @property
    def action_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Finite bounds of the env's action space, if it has them (used for the safety layer)."""
        return action_bounds(self.env)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> dict[str, Any]:
        obs, info = self.env.reset(seed=self.seed if seed is None else seed, options=options)
        self._obs, self.info = dict(obs), dict(info)
        self.steps, self.terminated, self.truncated, self.reward = 0, False, False, 0.0
        return self.observe()

    def observe(self) -> dict[str, Any]:
        if self._obs is None:
            return self.reset()
        obs = dict(self._obs)
        obs.setdefault("task", self.prompt)
        return obs

    def act(self, action: np.ndarray) -> None:
        obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        self._obs, self.info = dict(obs), dict(info)
        self.reward = float(reward)
        self.terminated, self.truncated = bool(terminated), bool(truncated)
        self.steps += 1

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    def close(self) -> None:
        self.env.close()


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
        return SimRobot(name, **kwargs)
    if kind == "kinematic" and name.isdigit():
        return KinematicRobot(np.zeros(int(name), np.float32), control_rate_hz=kwargs.get("control_rate_hz") or 50.0)
    if kind == "piper":
        return PiperRobot(parse_piper_spec(name, control_rate_hz=kwargs.get("control_rate_hz"),
                                           cameras=kwargs.get("cameras") or None, task=kwargs.get("prompt")))
    raise ValueError(f"robot: expected 'sim:<task>' (e.g. sim:transfer_cube), 'kinematic:<dim>' or "
                     f"'piper:left=CAN,right=CAN', got {spec!r}")
