"""Simulated inference latency in simulated time.

On a robot the world keeps moving while the policy computes. Here that is made exact and
deterministic: the deploy loop takes an observation, asks the policy, and the environment
advances exactly `delay` control steps (executing whatever the deploy buffer still holds)
before the new chunk may be used. Wall-clock time plays no part, so strategies (synchronous,
naive async, smoothing, RTC) can be compared for any delay d.

    obs = env.reset(seed=0)[0]
    chunk_request = obs                           # the policy sees this observation
    result = advance(env, buffer.pop, delay=d)   # d steps pass while it "computes"
    new_chunk = policy.predict_chunk(chunk_request, delay=d)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np


@dataclass
class AdvanceResult:
    """What happened during the `steps` control steps that passed."""

    observation: dict[str, np.ndarray]
    info: dict[str, Any]
    steps: int
    rewards: list[float] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    terminated: bool = False
    truncated: bool = False

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


def advance(env: gym.Env, next_action: Callable[[], np.ndarray], delay: int,
            observation: dict[str, np.ndarray] | None = None, info: dict[str, Any] | None = None) -> AdvanceResult:
    """Step `env` exactly `delay` control steps (fewer only if the episode ends), taking each
    action from `next_action()` (e.g. the deploy buffer's next action, or hold-last).

    `observation`/`info` are returned unchanged when `delay` is 0.
    """
    if int(delay) != delay or delay < 0:
        raise ValueError(f"delay={delay!r}: expected a whole number of control steps >= 0")
    result = AdvanceResult(observation=observation if observation is not None else {}, info=info or {}, steps=0)
    for _ in range(int(delay)):
        action = np.asarray(next_action(), dtype=np.float32)
        obs, reward, terminated, truncated, step_info = env.step(action)
        result.observation, result.info = obs, step_info
        result.rewards.append(float(reward))
        result.actions.append(action)
        result.steps += 1
        if terminated or truncated:
            result.terminated, result.truncated = bool(terminated), bool(truncated)
            break
    return result


def step_with_latency(env: gym.Env, observation: dict[str, np.ndarray],
                      compute: Callable[[dict[str, np.ndarray]], Any], next_action: Callable[[], np.ndarray],
                      delay: int) -> tuple[Any, AdvanceResult]:
    """Run `compute(observation)` (the policy) "while" the env advances `delay` steps.

    The policy sees the observation from BEFORE the delay (as on a real robot); its output is
    returned together with what happened meanwhile, so the caller can align the chunk (drop the
    `delay` stale actions, smooth, ...).
    """
    output = compute(observation)
    return output, advance(env, next_action, delay, observation=observation)
