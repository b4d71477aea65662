"""Fixtures of the LeRobot interoperability tests (helpers in side_venv.py)."""

from .side_venv import lerobot_python  # noqa: F401  (fixture)
