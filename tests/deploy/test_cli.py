"""`chi0 serve` as a real process answering the real openpi client; `chi0 deploy` against it."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from chi0.cli.main import main
from chi0.utils import read_json

openpi_ws = pytest.importorskip("openpi_client.websocket_client_policy")
# openpi-client 0.1.2 uses websockets' pre-17.1 connect() style; not our code
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def served(tiny_checkpoint):
    port = _free_port()
    env = dict(os.environ, CHI0_API_KEY="k3y", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "chi0", "serve", "--policy", str(tiny_checkpoint),
                             "--port", str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"chi0 serve exited: {proc.stdout.read().decode()}")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        yield port
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_serve_cli_answers_openpi_client(served):
    client = openpi_ws.WebsocketClientPolicy(host="127.0.0.1", port=served, api_key="k3y")
    out = client.infer({"observation.state": np.zeros(14, np.float32), "task": "transfer the cube"})
    assert out["actions"].shape == (10, 14) and np.isfinite(out["actions"]).all()


def test_deploy_cli_drives_a_robot_from_a_server(served, tmp_path, capsys):
    code = main(["deploy", "--policy", f"ws://127.0.0.1:{served}", "--api-key", "k3y", "--robot", "kinematic:14",
                 "--buffer", "smoothing+rtc", "--latency", "4", "--steps", "40", "--out", str(tmp_path)])
    assert code == 0
    result = read_json(tmp_path / "deploy_result.json")
    ep = result["episodes"][0]
    assert result["clock"] == "simulated" and ep["steps"] == 40 and ep["chunks_integrated"] >= 3
    assert ep["held_ticks"] == 4  # only while the first chunk was in flight
    assert "api_key" not in result["config"]
    assert "deploy: " in capsys.readouterr().out


def test_deploy_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["deploy", "--policy", str(tmp_path / "missing"), "--robot", "kinematic:14"]) == 1
    assert "policy checkpoint folder not found" in capsys.readouterr().err
    assert main(["deploy", "--policy", str(tmp_path), "--robot", "mars:rover"]) == 1
