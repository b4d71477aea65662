"""`chi0 data view`: a Rerun recording of one episode holding its camera, curve and χ0 label streams."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from chi0.cli.main import main

rr = pytest.importorskip("rerun", reason="rerun-sdk (chi0[view]) not installed")
RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
N = 12


def _labelled(root: Path) -> Path:
    from chi0.data import create_dataset

    vec = lambda n: {"dtype": "float32", "shape": [n], "names": [f"j{i}" for i in range(n)]}  # noqa: E731
    one = lambda d: {"dtype": d, "shape": [1], "names": None}  # noqa: E731
    w = create_dataset(root, fps=10, video_codec="h264", features={
        "observation.state": vec(4), "action": vec(4), "stage_index": one("int64"), "progress_gt": one("float32"),
        "advantage": one("float32"), "advantage_indicator": one("bool"), "intervention": one("bool"),
        "observation.images.top": {"dtype": "video", "shape": [16, 24, 3], "names": None}})
    for e in range(2):
        for t in range(N + e):
            img = np.full((16, 24, 3), (10 * t) % 256, np.uint8)
            w.add_frame({"observation.state": np.full(4, t, np.float32), "action": np.full(4, -t, np.float32),
                         "stage_index": np.int64(t // 6), "progress_gt": np.float32(t / N),
                         "advantage": np.float32(0.1 * t), "advantage_indicator": bool(t % 2),
                         "intervention": t > 8, "observation.images.top": img, "task": "fold the towel"})
        w.save_episode()
    w.finalize()
    return root


def _entities(rrd: Path) -> dict[str, int]:
    """Entity path -> logged rows, read back with rerun's own `rerun rrd print`."""
    text = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    rows: dict[str, int] = {}
    for m in re.finditer(r"with (\d+) rows .*? - (/\S+) - data columns: \[([^\]]*)\]", text):
        rows[m.group(2)] = rows.get(m.group(2), 0) + int(m.group(1))
    return rows


def test_view_writes_a_recording_with_every_stream(tmp_path, capsys):
    ds = _labelled(tmp_path / "ds")
    out = tmp_path / "ep1.rrd"
    assert main(["data", "view", str(ds), "--episode", "1", "--out", str(out)]) == 0
    assert out.is_file() and "data view:" in capsys.readouterr().out
    subprocess.run([RERUN, "rrd", "verify", str(out)], check=True, capture_output=True)
    rows = _entities(out)
    assert rows.get("/cameras/top") == N + 1  # every frame of episode 1 (13 frames)
    for j in range(4):
        assert rows.get(f"/state/j{j}") == N + 1 and rows.get(f"/action/j{j}") == N + 1
    for label in ("stage_index", "progress_gt", "advantage", "advantage_indicator", "intervention"):
        assert rows.get(f"/labels/{label}") == N + 1, label
    assert "/task" in rows
    assert (tmp_path / "ep1.rrd.result.json").is_file()


def test_view_default_path_and_bad_episode(tmp_path, capsys):
    ds = _labelled(tmp_path / "ds")
    assert main(["data", "view", str(ds)]) == 0
    assert (tmp_path / "ds_episode_0.rrd").is_file()
    assert main(["data", "view", str(ds), "--episode", "5"]) == 1
    assert "episode 5 out of range" in capsys.readouterr().err


def test_view_serves_the_web_viewer(tmp_path):
    import socket
    import urllib.request

    from chi0.data.view import view_episode

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    res = view_episode(_labelled(tmp_path / "ds"), 0, serve=True, web_port=ports[0], grpc_port=ports[1])
    assert str(ports[1]) in res["serving"] and res["frames"] == N
    with urllib.request.urlopen(f"http://127.0.0.1:{ports[0]}/", timeout=30) as r:
        assert r.status == 200 and b"<html" in r.read(2000).lower()
