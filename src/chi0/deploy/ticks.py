"""A progress bar over a robot's control ticks, so a deploy episode shows it is moving (not 27 s of silence)."""

from __future__ import annotations

from typing import Any

import numpy as np


class TickProgress:
    """Wraps a `Robot`: every `act` advances the bar by one tick; everything else is the robot's own."""

    def __init__(self, robot: Any, bar: Any) -> None:
        self._robot = robot
        self._bar = bar

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)

    def act(self, action: np.ndarray) -> None:
        self._robot.act(action)
        self._bar.update(1)
        info = getattr(self._robot, "info", None) or {}
        if "score" in info and self._bar.n % 25 == 0:
            self._bar.set_postfix(score=info.get("score"), refresh=False)


def env_step_limit(env: Any) -> int | None:
    """The episode limit of a simulated env (or of a robot's `.env`); None when it has none."""
    if hasattr(env, "act"):  # a robot: its simulator, if it has one
        env = getattr(env, "env", None)
    if env is None:
        return None
    spec = getattr(env, "spec", None)
    limit = getattr(spec, "max_episode_steps", None) if spec is not None else None
    if limit is None:
        limit = getattr(getattr(env, "unwrapped", env), "max_steps", None)
    return int(limit) if isinstance(limit, int) and limit > 0 else None


def default_out(kind: str) -> str:
    """`runs/<kind>/<YYYYmmdd-HHMMSS>[-k]`: where a job writes its JSON result when not told."""
    import time
    from pathlib import Path

    base = Path("runs") / kind / time.strftime("%Y%m%d-%H%M%S")
    out, k = base, 1
    while out.exists():
        out, k = base.with_name(f"{base.name}-{k}"), k + 1
    return str(out)
