"""The `Policy` protocol: the one surface every other layer uses to get actions.

Built-in checkpoints and policies behind an openpi-protocol server implement it (anything else, a LeRobot
policy included, comes in behind such a server), so deployment, evaluation and DAgger never care where a chunk comes from.

Observation convention (LeRobot names): `observation.state` float32 `[S]`,
`observation.images.<camera>` uint8 HWC, optional `observation.environment_state`,
and `task` (the prompt string). A chunk is float32 `[H, A]`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

Indicator = Literal["positive", "negative"] | None
"""Advantage indicator a policy is conditioned on; None means unconditioned."""

Observation = Mapping[str, Any]

INDICATOR_VALUES = (None, "positive", "negative")
MAX_DELAY = 10_000


def check_indicator(indicator: Any) -> Indicator:
    """The indicator of a request, or ValueError naming what came instead."""
    if indicator not in INDICATOR_VALUES:
        raise ValueError(f"indicator: expected 'positive', 'negative' or None, got {indicator!r}")
    return indicator


def check_prefix(prefix: Any, action_dim: int | None) -> np.ndarray:
    """The RTC prefix of a request as float32 `[P, A]` (P may be 0), or ValueError naming the problem.

    One check for every entry point (the policy server's requests and in-process calls), so a
    request the server accepts is one the policy accepts."""
    pre = np.asarray(prefix, dtype=np.float32)
    if pre.ndim != 2 or (action_dim and pre.shape[1] != action_dim):
        raise ValueError(f"prefix: expected shape [P, {action_dim}], got {list(pre.shape)}")
    if not np.isfinite(pre).all():
        raise ValueError("prefix: contains NaN or inf")
    return pre


def check_delay(delay: Any) -> int:
    """The RTC delay of a request in control ticks (0..MAX_DELAY), or ValueError."""
    if isinstance(delay, np.integer):
        delay = int(delay)
    if not isinstance(delay, int) or isinstance(delay, bool) or delay < 0 or delay > MAX_DELAY:
        raise ValueError(f"delay: expected a non-negative integer, got {delay!r}")
    return delay


@dataclass(frozen=True)
class PolicyMetadata:
    """What a caller must know about a policy before asking it for chunks."""

    action_dim: int
    chunk_length: int
    control_rate_hz: float = 50.0
    state_dim: int | None = None
    cameras: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Policy(Protocol):
    """Anything that maps an observation to a chunk of future actions."""

    @property
    def metadata(self) -> PolicyMetadata: ...

    def predict_chunk(
        self,
        observation: Observation,
        *,
        prefix: np.ndarray | None = None,
        delay: int = 0,
        indicator: Indicator = None,
    ) -> np.ndarray:
        """Return a float32 `[H, A]` chunk starting at the observation's time step.

        `prefix` (`[P, A]`) is the not-yet-executed part of the previous chunk that
        real-time chunking keeps frozen (soft-masked); `delay` is how many of its
        actions will execute while this call computes. Policies that cannot use a
        prefix ignore it.
        """
        ...
