"""Safety layer: the last thing between a policy and the motors.

Two checks, because they fail differently: a chunk with NaN/inf (or the wrong shape) is dropped
whole before it reaches the buffer — nothing in it can be trusted — while each executed action is
clipped to joint limits and to a maximum change per control tick, so even a valid but wild chunk
cannot command a jump. If an action still comes out non-finite the last safe action is held.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ALOHA_JOINT_LIMITS", "SafetyConfig", "SafetyLayer"]

# ALOHA / ViperX 300s joint ranges in radians (waist, shoulder, elbow, forearm roll, wrist angle, wrist rotate)
# and the normalised gripper in gym-aloha's action space [0, 1]; generous bounds, not a tuning.
_ARM_LO = [-3.14, -1.85, -1.76, -3.14, -1.87, -3.14, -0.1]
_ARM_HI = [3.14, 1.26, 1.61, 3.14, 2.23, 3.14, 1.1]
ALOHA_JOINT_LIMITS = (
    np.array(_ARM_LO + _ARM_LO, dtype=np.float32),
    np.array(_ARM_HI + _ARM_HI, dtype=np.float32),
)
"""(lower, upper) for the 14-d dual-arm layout `[left 6, left gripper, right 6, right gripper]`."""


@dataclass(frozen=True)
class SafetyConfig:
    """Limits applied to every action. `None` disables a check (NaN/inf rejection is always on)."""

    lower: list[float] | None = None
    upper: list[float] | None = None
    max_delta: float | list[float] | None = 0.2
    """Largest allowed change of any joint between consecutive control ticks (radians/tick)."""
    action_dim: int | None = None

    def __post_init__(self) -> None:  # a SafetyConfig that exists is one that can be safe (chi0.utils.config)
        self.limits()

    def limits(self) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """(lower, upper, max_delta) as float32 scalars or per-joint vectors (None: that check is off)."""
        lo = _limit_vector(self.lower, "lower", self.action_dim)
        hi = _limit_vector(self.upper, "upper", self.action_dim)
        dmax = _limit_vector(self.max_delta, "max_delta", self.action_dim)
        if lo is not None and hi is not None:
            if lo.shape != hi.shape:
                raise ValueError(f"safety: lower has {lo.size} values, upper {hi.size}")
            if np.any(lo > hi):
                raise ValueError(f"safety: lower {self.lower} exceeds upper {self.upper} somewhere")
        if dmax is not None and not np.all(dmax > 0):
            # a negative max change turns the rate clip inside out: every tick moves by |max_delta|
            # *away* from the last action, past any limit; zero freezes the robot. Neither is safe.
            raise ValueError(f"safety: max_delta must be > 0 per joint (None disables the check), got {self.max_delta}")
        return lo, hi, dmax


def _limit_vector(value: Any, name: str, action_dim: int | None) -> np.ndarray | None:
    """A limit as a float32 scalar or per-joint vector; refuse NaN/inf and a wrong joint count."""
    if value is None:
        return None
    try:
        arr = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError):
        raise ValueError(f"safety: {name} must be a number or a list of numbers, got {value!r}") from None
    if arr.ndim > 1 or not np.isfinite(arr).all():
        raise ValueError(f"safety: {name} must be finite numbers (a scalar or one per joint), got {value!r}")
    if arr.ndim == 1 and action_dim is not None and arr.size != action_dim:
        raise ValueError(f"safety: {name} has {arr.size} values, the action has {action_dim} joints")
    return arr


@dataclass
class SafetyLayer:
    """Applies `SafetyConfig` and counts what it had to do (for the run's result)."""

    config: SafetyConfig = field(default_factory=SafetyConfig)
    last_safe: np.ndarray | None = None
    chunks_rejected: int = 0
    actions_clipped: int = 0
    actions_held: int = 0

    def __post_init__(self) -> None:
        self._lo, self._hi, self._dmax = self.config.limits()

    def start_from(self, state: Any) -> bool:
        """Take the robot's current joint position as the last safe action, so that the very first
        command is rate-limited too (without it, a first chunk far from where the robot stands
        would be executed in one jump). Ignored when a safe action exists already or `state` is not
        a finite vector of the action's size; returns whether it was used."""
        if self.last_safe is not None or state is None:
            return False
        arr = np.asarray(state, dtype=np.float32).reshape(-1)
        dim = self.config.action_dim
        if (dim is not None and arr.shape[0] != dim) or not np.isfinite(arr).all():
            return False
        if self._lo is not None or self._hi is not None:
            arr = np.clip(arr, self._lo, self._hi)
        self.last_safe = arr.copy()
        return True

    def check_chunk(self, chunk: Any) -> np.ndarray | None:
        """Return the chunk as float32 `[H, A]`, or None (and count it) when it must be dropped."""
        try:
            arr = np.asarray(chunk, dtype=np.float32)
        except (TypeError, ValueError):
            self.chunks_rejected += 1
            return None
        dim = self.config.action_dim
        if arr.ndim != 2 or arr.shape[0] == 0 or (dim is not None and arr.shape[1] != dim):
            self.chunks_rejected += 1
            return None
        if not np.isfinite(arr).all():
            self.chunks_rejected += 1
            return None
        return arr

    def filter(self, action: np.ndarray | None) -> np.ndarray | None:
        """The action to send: limited, rate-clipped; the last safe one when `action` is None or bad."""
        if action is None or not np.isfinite(action).all():
            if action is not None:
                self.actions_held += 1
            return None if self.last_safe is None else self.last_safe.copy()
        out = np.asarray(action, dtype=np.float32).copy()
        if self._lo is not None or self._hi is not None:
            out = np.clip(out, self._lo, self._hi)
        if self._dmax is not None and self.last_safe is not None:
            out = np.clip(out, self.last_safe - self._dmax, self.last_safe + self._dmax)
        if not np.array_equal(out, action):
            self.actions_clipped += 1
        self.last_safe = out
        return out.copy()

    def stats(self) -> dict[str, int]:
        return {
            "chunks_rejected": self.chunks_rejected,
            "actions_clipped": self.actions_clipped,
            "actions_held": self.actions_held,
        }
