"""Issue 17 §2: against a server that resets, restarts or is not there yet, deploy holds, reconnects
with backoff and resumes — every transport failure is "policy unavailable" — and reports outages."""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time

import numpy as np
import pytest

from chi0.deploy import AsyncRuntime, KinematicRobot, SafetyConfig, SafetyLayer, make_buffer
from chi0.deploy.episode import EpisodeConfig, PolicyUnavailable, run_simulated
from chi0.deploy.serve.client import WebsocketPolicy
from chi0.deploy.serve.server import PolicyServer, ServerConfig
from chi0.policy.scripted import ReplayPolicy


class ResettingListener:
    """Accepts TCP connections on `port` and resets each at once (SO_LINGER 0): a server restarting."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", port))
        self.sock.listen()
        self.port = self.sock.getsockname()[1]
        self.accepted = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.accepted += 1
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.close()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept(); close() alone does not
        self.sock.close()
        self._thread.join(5)


def test_reset_during_the_handshake_is_policy_unavailable():
    listener = ResettingListener()
    try:
        with pytest.raises(PolicyUnavailable):
            WebsocketPolicy(f"ws://127.0.0.1:{listener.port}", timeout_s=2)
    finally:
        listener.close()
    assert listener.accepted >= 1


def _restart_schedule(port: int, chunk: np.ndarray):
    """on_tick: server dies at tick 10, the port resets handshakes until tick 40, then a new server."""
    state: dict = {"server": PolicyServer(ReplayPolicy(chunk), ServerConfig(port=port)).start()}

    def on_tick(t: int) -> None:
        if t == 10:
            state["server"].stop()
            state["server"] = ResettingListener(port)
        if t == 40:
            state["server"].close()
            state["server"] = PolicyServer(ReplayPolicy(chunk + 0.5), ServerConfig(port=port)).start()

    return state, on_tick


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_simulated_time_deploy_survives_handshake_resets_and_reconnects():
    port = _free_port()
    chunk = np.zeros((1, 10, 14), np.float32)
    state, on_tick = _restart_schedule(port, chunk)
    client = WebsocketPolicy(f"ws://127.0.0.1:{port}", timeout_s=2)
    try:
        res = run_simulated(client, KinematicRobot(np.zeros(14)), make_buffer("smoothing"), on_tick=on_tick,
                            config=EpisodeConfig(delay=2, max_steps=120, retry_after=2),
                            safety=SafetyLayer(SafetyConfig(max_delta=0.05)))
    finally:
        client.close()
        state["server"].stop() if isinstance(state["server"], PolicyServer) else state["server"].close()
    summary = res.summary()
    assert res.steps == 120
    assert summary["outages"] == 1 and summary["reconnects"] == 1 and summary["failures"] >= 3
    assert summary["held_ticks"] > 0 and not res.held[-10:].any()
    assert res.actions[-1].min() > 0.4  # resumed on the new server's actions
    # backoff: retries spread out (2, 4, 8, 16 ticks), not one request every few ticks of the outage
    assert summary["failures"] <= 5


def test_wall_clock_deploy_survives_handshake_resets_and_reconnects():
    port = _free_port()
    chunk = np.zeros((1, 20, 14), np.float32)
    state = {"server": PolicyServer(ReplayPolicy(chunk), ServerConfig(port=port)).start()}

    def outage() -> None:
        time.sleep(0.3)
        state["server"].stop()
        state["server"] = ResettingListener(port)
        time.sleep(0.6)
        state["server"].close()
        state["server"] = PolicyServer(ReplayPolicy(chunk + 0.01), ServerConfig(port=port)).start()

    client = WebsocketPolicy(f"ws://127.0.0.1:{port}", timeout_s=2)
    rt = AsyncRuntime(client, KinematicRobot(np.zeros(14), control_rate_hz=100), make_buffer("naive_async"),
                      retry_s=0.02)
    killer = threading.Thread(target=outage)
    killer.start()
    try:
        res = rt.run(max_steps=300)  # 3 s at 100 Hz; the outage is 0.3-0.9 s
    finally:
        killer.join()
        client.close()
        state["server"].stop()
    summary = res.summary()
    assert res.steps == 300 and summary["failures"] >= 1 and summary["outages"] >= 1
    assert summary["reconnects"] == summary["outages"]
    assert res.actions[-1].min() > 0.005  # the new server's chunk executed after the outage


def test_deploy_to_a_server_that_is_not_running_is_one_line(capsys):
    from chi0.cli.main import main

    port = _free_port()
    t0 = time.perf_counter()
    code = main(["deploy", "--policy", f"ws://127.0.0.1:{port}", "--robot", "kinematic:14", "--latency", "2",
                 "--steps", "10", "--wait-for-server", "0.5"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and time.perf_counter() - t0 < 10
    assert len([line for line in err if line.startswith("chi0: error:")]) == 1
    assert "Traceback" not in "\n".join(err) and "no policy server answering" in err[-1] and str(port) in err[-1]


def test_deploy_waits_for_a_server_that_starts_late():
    from chi0.deploy.jobs import load_any_policy

    port = _free_port()
    holder: dict = {}
    starter = threading.Timer(0.6, lambda: holder.setdefault(
        "server", PolicyServer(ReplayPolicy(np.zeros((1, 10, 14), np.float32)), ServerConfig(port=port)).start()))
    starter.start()
    try:
        policy = load_any_policy(f"ws://127.0.0.1:{port}", wait_s=20)
        assert policy.metadata.action_dim == 14
        policy.close()
    finally:
        starter.join()
        holder["server"].stop()


class FlakyPolicy(ReplayPolicy):
    """Fails calls 3-5 of every 8 (the server answers 'policy error'): outages mid-episode."""

    def predict_chunk(self, observation, **kw):
        out = super().predict_chunk(observation, **kw)
        if len(self.calls) % 8 in (3, 4, 5):
            raise RuntimeError("inference blew up")
        return out


def test_outages_appear_in_the_summary_line_and_json(tmp_path, capsys):
    from chi0.deploy.jobs import DeployConfig, run_deploy
    from chi0.utils import read_json

    server = PolicyServer(FlakyPolicy(np.zeros((1, 10, 14), np.float32)), ServerConfig(port=0)).start()
    try:
        result = run_deploy(DeployConfig(policy=server.url, robot="kinematic:14", buffer="sync", latency=1,
                                         steps=150, episodes=2, out=str(tmp_path)))
    finally:
        server.stop()
    line = capsys.readouterr().out.strip().splitlines()[-1]
    totals = result["outage"]
    assert totals["failures"] > 0 and totals["outages"] > 0 and totals["reconnects"] > 0 and totals["held_ticks"] > 0
    assert totals["failures"] == sum(ep["failures"] for ep in result["episodes"])
    for key in ("held_ticks", "outages", "reconnects", "dropped_chunks"):
        assert f"{key}={totals[key]}" in line
    assert read_json(tmp_path / "deploy_result.json")["outage"] == totals
