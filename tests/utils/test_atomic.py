"""Atomic writes: a killed writer never leaves a partial file under the final name."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from chi0.utils import atomic_dir, atomic_write, atomic_write_text, read_json, write_json

_WRITER = """
import sys, time
from chi0.utils import atomic_write
path = sys.argv[1]
with atomic_write(path, "wb") as fh:
    block = b"N" * (1 << 20)
    for i in range(10_000):          # up to 10 GB: far more than it can write before being killed
        fh.write(block)
        if i == 3:
            print("writing", flush=True)
        time.sleep(0.001)
"""


def test_sigkill_mid_write_keeps_previous_file(tmp_path: Path) -> None:
    target = tmp_path / "big.bin"
    target.write_bytes(b"OLD CONTENT")
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(target)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "writing"
    # Let it write a few more MB, then kill it without any chance to clean up.
    deadline = time.time() + 10
    while time.time() < deadline:
        partial = [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
        if partial and partial[0].stat().st_size > 8 << 20:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert target.read_bytes() == b"OLD CONTENT"
    finals = [p.name for p in tmp_path.iterdir() if not p.name.startswith(".tmp-")]
    assert finals == ["big.bin"]


def test_exception_leaves_no_temp_and_no_target(tmp_path: Path) -> None:
    target = tmp_path / "x.json"
    with pytest.raises(RuntimeError), atomic_write(target, "w") as fh:
        fh.write("{half")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_replaces_only_when_complete(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("one")
    assert (out / "a.txt").read_text() == "one"
    with pytest.raises(FileExistsError), atomic_dir(out):
        pass
    with pytest.raises(RuntimeError), atomic_dir(out, overwrite=True) as tmp:
        (tmp / "a.txt").write_text("two")
        raise RuntimeError("interrupted")
    assert (out / "a.txt").read_text() == "one"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    with atomic_dir(out, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("two")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]


def test_write_json_converts_numpy_and_nan(tmp_path: Path) -> None:
    import numpy as np

    path = write_json(tmp_path / "r.json", {"a": np.arange(3), "b": np.float32(0.5), "c": float("nan")})
    assert read_json(path) == {"a": [0, 1, 2], "b": 0.5, "c": None}


def test_read_json_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    atomic_write_text(bad, "{not json")
    with pytest.raises(ValueError, match="bad.json"):
        read_json(bad)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        read_json(tmp_path / "missing.json")
