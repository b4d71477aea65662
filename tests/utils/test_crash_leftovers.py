"""Issue 17 §5: what killed runs leave behind is cleaned by the next run, an overwrite never makes the
path disappear (atomic exchange, or restore on next open), and outputs honour the umask."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from chi0.utils import atomic as atomic_mod
from chi0.utils import atomic_dir, atomic_write_text

_KILLED_BUILD = """
import os, sys, time
from chi0.utils import atomic_dir
with atomic_dir(sys.argv[1], overwrite=True) as tmp:
    (tmp / "model.safetensors").write_bytes(b"x" * (1 << 20))
    print("building", flush=True)
    time.sleep(60)
"""


def _kill_mid_build(final: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_BUILD, str(final)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "building"
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)


def test_next_run_removes_leftovers_of_killed_runs_and_says_so(tmp_path, caplog):
    final = tmp_path / "merged"

    def leftovers() -> list[str]:
        return sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp-merged."))

    with caplog.at_level(logging.WARNING):
        _kill_mid_build(final)
        first = leftovers()
        assert len(first) == 1  # the killed run left its model-sized temp folder
        _kill_mid_build(final)  # the next run of the same job removes it (and is killed in turn)
        assert len(leftovers()) == 1 and leftovers() != first
        with atomic_dir(final) as tmp:
            (tmp / "ok").write_text("done")
    assert [p.name for p in tmp_path.iterdir()] == ["merged"]
    assert sum("left by a killed run" in r.getMessage() for r in caplog.records) == 1


def test_a_live_writers_temp_folder_is_never_touched(tmp_path):
    final = tmp_path / "data"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = tmp_path / f".tmp-data.{sleeper.pid}.abcd"
        live.mkdir()
        with atomic_dir(final) as tmp:
            (tmp / "f").write_text("1")
        assert live.is_dir()
    finally:
        sleeper.kill()
        sleeper.wait()


def test_overwrite_never_leaves_the_path_missing(tmp_path, monkeypatch):
    if not atomic_mod.exchange_paths(*_two_dirs(tmp_path)):
        pytest.skip("this filesystem has no renameat2(RENAME_EXCHANGE); the restore-on-open fallback applies")
    final = tmp_path / "dataset"
    with atomic_dir(final) as tmp:
        (tmp / "v").write_text("1")
    real_replace = os.replace
    seen_missing = []

    def watching_replace(src, dst):  # every rename during the overwrite must find `final` in place
        seen_missing.append(not final.exists())
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", watching_replace)
    with atomic_dir(final, overwrite=True) as tmp:
        (tmp / "v").write_text("2")
    assert (final / "v").read_text() == "2"
    assert not any(seen_missing)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def _two_dirs(root: Path) -> tuple[Path, Path]:
    a, b = root / "probe_a", root / "probe_b"
    a.mkdir()
    b.mkdir()
    (a / "marker").write_text("a")
    return a, b


def test_a_dataset_swapped_out_by_a_killed_overwrite_is_restored_on_open(tmp_path):
    import numpy as np

    from chi0.data import create_dataset, open_dataset

    final = tmp_path / "ds"
    w = create_dataset(final, fps=10, features={"observation.state": {"dtype": "float32", "shape": [2]},
                                                "action": {"dtype": "float32", "shape": [2]}})
    for n in (5, 6):
        for _ in range(n):
            w.add_frame({"observation.state": np.zeros(2, np.float32), "action": np.zeros(2, np.float32),
                         "task": "t"})
        w.save_episode()
    w.finalize()
    # the fallback's first rename happened, then the process (a dead PID) was killed before the second
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    os.replace(final, tmp_path / f".old-ds.{dead.pid}")
    ds = open_dataset(final)  # what `data info` and `sim collect` open
    assert ds.num_episodes == 2 and final.is_dir()
    assert not any(p.name.startswith(".old-") for p in tmp_path.iterdir())


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_outputs_honour_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        with atomic_dir(tmp_path / "out") as tmp:
            (tmp / "inner").mkdir()
        atomic_write_text(tmp_path / "out" / "result.json", "{}")
    finally:
        os.umask(old)
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o777 & ~mask
    assert (tmp_path / "out" / "result.json").stat().st_mode & 0o777 == 0o666 & ~mask


def test_fallback_swap_without_exchange_replaces_and_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(atomic_mod, "exchange_paths", lambda a, b: False)  # kernel/filesystem without it
    final = tmp_path / "out"
    for version in ("1", "2"):
        with atomic_dir(final, overwrite=True) as tmp:
            (tmp / "v").write_text(version)
    assert (final / "v").read_text() == "2"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
