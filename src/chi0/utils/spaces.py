"""Gym-space helpers shared by the layers that drive an environment (deploy, dagger)."""

from __future__ import annotations

from typing import Any

import numpy as np


def action_bounds(env: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """Finite (low, high) bounds of `env.action_space` as float32, or None when it has none
    (the safety layer then clips nothing)."""
    space = getattr(env, "action_space", None)
    lo, hi = getattr(space, "low", None), getattr(space, "high", None)
    if lo is None or hi is None or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        return None
    return np.asarray(lo, dtype=np.float32), np.asarray(hi, dtype=np.float32)
