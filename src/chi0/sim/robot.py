"""The benchmark env as a robot: the one adapter every job drives a simulated episode through.

A `Robot` (what `chi0.deploy` drives) needs `control_period`, `observe()` and `act(action)`. Three
jobs drive the simulator that way — `chi0 deploy` / `eval sim` (in-process envs), `eval`'s
lockstep trials with envs in worker processes, and DAgger's recorded episodes — so the adapter
lives here, below all of them: `SimRobot` over an env, `HostedSimRobot` over env `index` of an
`EnvHosts` (its `act` only queues the step), and DAgger subclasses `SimRobot` to record frames.
The control period comes from the env's `render_fps`, the action limits from its action space
and an observation without a `task` gets the prompt the benchmark's datasets were recorded with.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from chi0.sim.tasks import TASK_PROMPTS, make_env
from chi0.sim.vector import EnvHosts
from chi0.utils.spaces import action_bounds

__all__ = ["HostedSimRobot", "SimRobot", "task_prompt"]


def task_prompt(task: str) -> str:
    """The prompt `chi0 sim collect` records a task's demonstrations with (policies are conditioned on it)."""
    return TASK_PROMPTS.get(task, task)


class SimRobot:
    """A `Robot` over a benchmark env (`make_env(task, seed=seed, **env_kwargs)` unless `env` is given):
    `act` steps it one control tick.

    It keeps what the trial records need: the last `info` (success, score, retries), the reward and
    whether the episode ended. Subclasses change how a step happens (`_step`) and when its outcome
    is in (`_settle`); everything a job reads goes through the same properties.
    """

    def __init__(self, task: str = "transfer_cube", *, env: Any | None = None, seed: int | None = 0,
                 control_rate_hz: float | None = None, prompt: str | None = None, **env_kwargs: Any) -> None:
        self.env = env if env is not None else make_env(task, seed=seed, **env_kwargs)
        self.task = task
        self.prompt = prompt or task_prompt(task)
        self.seed = seed
        fps = control_rate_hz or float(getattr(self.env, "metadata", {}).get("render_fps", 50) or 50)
        self._period = 1.0 / fps
        self.steps = 0
        self._obs: dict[str, Any] | None = None
        self._info: dict[str, Any] = {}
        self._reward = 0.0
        self._terminated = self._truncated = False

    @property
    def control_period(self) -> float:
        return self._period

    @property
    def action_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Finite bounds of the env's action space, if it has them (used for the safety layer)."""
        return action_bounds(self.env)

    def _settle(self) -> None:
        """Wait for a step in flight (hosted envs); an in-process step is done when `act` returns."""

    def _step(self, action: np.ndarray) -> None:
        self._land(*self.env.step(action))

    def _land(self, obs: Any, reward: float, terminated: bool, truncated: bool, info: Any) -> None:
        self._obs, self._info = dict(obs), dict(info)
        self._reward, self._terminated, self._truncated = float(reward), bool(terminated), bool(truncated)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> dict[str, Any]:
        self._settle()
        obs, info = self.env.reset(seed=self.seed if seed is None else seed, options=options)
        self._land(obs, 0.0, False, False, info)
        self.steps = 0
        return self.observe()

    @property
    def last_obs(self) -> dict[str, Any]:
        """The env's latest observation as it returned it (no `task` added; empty before a reset)."""
        self._settle()
        return self._obs or {}

    def observe(self) -> dict[str, Any]:
        self._settle()
        if self._obs is None:
            return self.reset()
        obs = dict(self._obs)
        obs.setdefault("task", self.prompt)
        return obs

    def act(self, action: np.ndarray) -> None:
        self._settle()
        self._step(np.asarray(action, dtype=np.float32))
        self.steps += 1

    @property
    def info(self) -> dict[str, Any]:
        self._settle()
        return self._info

    @property
    def reward(self) -> float:
        self._settle()
        return self._reward

    @property
    def terminated(self) -> bool:
        self._settle()
        return self._terminated

    @property
    def truncated(self) -> bool:
        self._settle()
        return self._truncated

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    def close(self) -> None:
        self.env.close()


class _HostedEnv:
    """Env `index` of an `EnvHosts`, as far as `SimRobot` uses an env (reset, metadata, action space)."""

    def __init__(self, hosts: EnvHosts, index: int) -> None:
        self.hosts, self.index = hosts, index
        self.metadata = hosts.metadata
        self.action_space = hosts.action_space

    def reset(self, seed: int | None, options: dict[str, Any] | None) -> Any:
        return self.hosts.reset(self.index, seed, options)

    def close(self) -> None:
        """The hosts own the env (closed with them)."""


class HostedSimRobot(SimRobot):
    """A `SimRobot` over env `index` of an `EnvHosts`; `act` does not wait.

    A worker replies with exactly what `env.step` / `env.reset` returned, so the records are the
    same as in-process. The step's reply is collected when anything of its outcome is read
    (`observe`, `info`, `done`, `reward`), so stepping many of these in a row runs their envs in
    parallel.
    """

    def __init__(self, hosts: EnvHosts, index: int, task: str, *, seed: int | None = 0,
                 prompt: str | None = None) -> None:
        super().__init__(task, env=_HostedEnv(hosts, index), seed=seed, prompt=prompt)
        self.hosts, self.index = hosts, index
        self._stepping = False

    def _settle(self) -> None:
        if self._stepping:
            self._stepping = False
            self._land(*self.hosts.result(self.index))

    def _step(self, action: np.ndarray) -> None:
        self.hosts.step_async(self.index, action)
        self._stepping = True
