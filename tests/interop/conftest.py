"""Fixtures of the LeRobot interoperability tests (helpers in side_venv.py).

`lerobot_python` is the LeRobot 0.4.4 side venv (`make lerobot-venv`, or `$CHI0_LEROBOT_PYTHON`);
`lerobot033_python` is the LeRobot 0.3.3 one (`make lerobot-venv-033`, or `$CHI0_LEROBOT033_PYTHON`), the last
LeRobot that reads and writes dataset format v2.1. Each skips, with the reason, where its venv is absent.
"""

from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path

import pytest

from .side_venv import REPO, lerobot_python  # noqa: F401  (fixture)

SKIP_REASON_033 = ("LeRobot 0.3.3 side venv not found: build it with `make lerobot-venv-033` (.venv-lerobot033) or "
                   "point CHI0_LEROBOT033_PYTHON at a Python with lerobot==0.3.3")


@functools.cache
def side_python_033() -> str | None:
    """The 0.3.3 side venv's python when it imports lerobot 0.3.3, else None."""
    candidates = [os.environ.get("CHI0_LEROBOT033_PYTHON"), str(REPO / ".venv-lerobot033" / "bin" / "python")]
    for exe in filter(None, candidates):
        if not Path(exe).is_file():
            continue
        probe = subprocess.run([exe, "-c", "import importlib.metadata as m; print(m.version('lerobot'))"],
                               capture_output=True, text=True, timeout=120)
        if probe.returncode == 0 and probe.stdout.strip() == "0.3.3":
            return exe
    return None


@pytest.fixture(scope="session")
def lerobot033_python() -> str:
    exe = side_python_033()
    if exe is None:
        pytest.skip(SKIP_REASON_033)
    return exe
