"""The shared vocabulary: LeRobot feature keys and the advantage-indicator prompt suffix.

Every layer speaks these names (the simulator writes them, the data layer stores them, the
policy reads them, the deploy client sends them), so they live once, here, at the bottom of
the package beside `chi0.utils` — as LeRobot keeps its own in `lerobot.utils.constants`.
This module imports nothing from chi0 and nothing heavy, so any layer may import it.

The indicator travels in two forms that must agree: the `advantage_indicator` column written
by `chi0 advantage label`, and the reference's prompt suffix "<task>, Advantage: positive".
`with_indicator` writes the suffix and `split_task` reads it back; nothing else spells it.
"""

from __future__ import annotations

import re

__all__ = [
    "ACTION_KEY",
    "ACTION_PAD_KEY",
    "ENV_KEY",
    "IMAGE_PREFIX",
    "INDICATORS",
    "INDICATOR_KEY",
    "STATE_KEY",
    "TASK_KEY",
    "camera_key",
    "camera_name",
    "split_task",
    "with_indicator",
]

STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
IMAGE_PREFIX = "observation.images."
ACTION_KEY = "action"
ACTION_PAD_KEY = "action_is_pad"
TASK_KEY = "task"
INDICATOR_KEY = "advantage_indicator"
INDICATORS = ("positive", "negative")

_SUFFIX_TEMPLATE = ", Advantage: {}"
_SUFFIX = re.compile(r",\s*Advantage:\s*(positive|negative)\s*$", re.IGNORECASE)


def camera_key(camera: str) -> str:
    """'top' -> 'observation.images.top' (a full key is returned unchanged)."""
    return camera if camera.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + camera


def camera_name(key: str) -> str:
    """'observation.images.top' -> 'top' (a bare name is returned unchanged)."""
    return key.removeprefix(IMAGE_PREFIX)


def split_task(task: str) -> tuple[str, str | None]:
    """'<task>, Advantage: positive' -> ('<task>', 'positive'); plain tasks -> (task, None)."""
    m = _SUFFIX.search(task)
    if m is None:
        return task, None
    return task[: m.start()], m.group(1).lower()


def with_indicator(task: str, indicator: str) -> str:
    """'<task>, Advantage: <indicator>'; an existing suffix is replaced, not stacked."""
    return split_task(task)[0] + _SUFFIX_TEMPLATE.format(indicator)
