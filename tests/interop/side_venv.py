"""The LeRobot 0.4.4 side venv (`make lerobot-venv`) as the peer for interoperability tests.

LeRobot pins torch<2.11, so it lives in its own venv (`.venv-lerobot`, or `$CHI0_LEROBOT_PYTHON`), not in
chi0's. Tests run the scripts in `side/` there as subprocesses (chi0 importable through PYTHONPATH=src) and
skip, with the reason, where that venv is absent.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
SIDE = Path(__file__).resolve().parent / "side"
SKIP_REASON = ("LeRobot 0.4.4 side venv not found: build it with `make lerobot-venv` (.venv-lerobot) or point "
               "CHI0_LEROBOT_PYTHON at a Python with lerobot==0.4.4")


@functools.cache
def side_python() -> str | None:
    """The side venv's python when it imports lerobot 0.4.4, else None."""
    candidates = [os.environ.get("CHI0_LEROBOT_PYTHON"), str(REPO / ".venv-lerobot" / "bin" / "python")]
    for exe in filter(None, candidates):
        if not Path(exe).is_file():
            continue
        probe = subprocess.run([exe, "-c", "import importlib.metadata as m; print(m.version('lerobot'))"],
                               capture_output=True, text=True, timeout=120)
        if probe.returncode == 0 and probe.stdout.strip().startswith("0.4."):
            return exe
    return None


def side_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO / "src"), "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1", "PYTHONHASHSEED": "0", "MPLBACKEND": "Agg"}


def run_side(script: str, *args: str, timeout: float = 600) -> Any:
    """Run `side/<script>` (or `-m module` when `script` starts with '-m ') in the side venv; its last
    stdout line is JSON, returned parsed."""
    exe = side_python()
    if exe is None:
        pytest.skip(SKIP_REASON)
    cmd = [exe, *script.split(" ", 1)] if script.startswith("-m ") else [exe, str(SIDE / script)]
    proc = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout, env=side_env(),
                          cwd=REPO)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-8000:])
        raise AssertionError(f"side venv: {' '.join(cmd[1:])} {' '.join(args)} failed (exit {proc.returncode}):\n"
                             f"{proc.stderr[-3000:]}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    return json.loads(lines[-1]) if lines and lines[-1].lstrip().startswith(("{", "[")) else proc.stdout


@pytest.fixture(scope="session")
def lerobot_python() -> str:
    exe = side_python()
    if exe is None:
        pytest.skip(SKIP_REASON)
    return exe
