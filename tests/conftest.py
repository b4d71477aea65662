"""Shared test fixtures: where LeRobot's fixtures live, quiet progress bars, headless GL."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("CHI0_NO_PROGRESS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

REPO = Path(__file__).resolve().parents[1]
# Shipped with the repo (written by the real LeRobot, see tests/fixtures/README.md), so a clone with nothing
# beside it runs every test that reads them.
SHIPPED_FIXTURES = REPO / "tests" / "fixtures" / "lerobot"


def _fixtures_root() -> Path:
    env = os.environ.get("CHI0_FIXTURES")
    return Path(env) if env else SHIPPED_FIXTURES


@pytest.fixture(scope="session")
def lerobot_fixtures() -> Path:
    """`tests/fixtures/lerobot` (or `$CHI0_FIXTURES`), written by the real LeRobot library (read-only)."""
    root = _fixtures_root()
    if not root.is_dir():
        pytest.fail(f"LeRobot fixtures not found at {root} (they ship in tests/fixtures/lerobot; "
                    f"CHI0_FIXTURES overrides)")
    return root
