"""Issue 17 §1: no request can freeze `chi0 serve`, no non-finite action is ever sent, idle and
half-sent connections are closed with a logged reason, and array decoding is zero-copy."""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
import tracemalloc

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from chi0.deploy.serve import codec
from chi0.deploy.serve.codec import DecodeError, packb, unpackb
from chi0.deploy.serve.server import PolicyServer, ServerConfig
from chi0.policy.scripted import ReplayPolicy


def obs(**extra) -> dict:
    return {"observation.state": np.full(14, 0.1, np.float32), "task": "t", **extra}


def serve(policy=None, **cfg) -> PolicyServer:
    policy = policy or ReplayPolicy(np.zeros((1, 10, 14), np.float32))
    return PolicyServer(policy, ServerConfig(host="127.0.0.1", port=0, **cfg)).start()


def ask(ws, payload: bytes):
    ws.send(payload)
    return ws.recv(timeout=30)


HOSTILE = {
    "ints": lambda n: {"observation.state": np.zeros(14, np.float32), "x": [0] * n},
    "empty_maps": lambda n: {"x": [{}] * n},
    "nested": lambda n: {"x": [[0] * 64] * (n // 64)},
}


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_decoding_stops_at_the_element_cap_before_materialising(kind):
    frame = packb(HOSTILE[kind](4_000_000))  # 4-8 MiB: seconds and gigabytes in msgpack.unpackb
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(DecodeError, match="elements"):
        unpackb(frame)
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert elapsed < 0.5, elapsed
    assert peak < 8 * 1024 * 1024, peak  # bounded by the caps, not by the frame


def test_decode_limits_are_configurable_and_depth_is_capped():
    msg = {"a": list(range(50))}
    assert unpackb(packb(msg)) == msg
    with pytest.raises(DecodeError, match="more than 20 elements"):
        unpackb(packb(msg), limits=codec.DecodeLimits(max_elements=20))
    deep: list = []
    for _ in range(40):
        deep = [deep]
    with pytest.raises(DecodeError, match="deeper than 32"):
        unpackb(packb(deep))
    with pytest.raises(DecodeError, match="decode to more than"):
        unpackb(packb({"s": "x" * 5000}), limits=codec.DecodeLimits(max_decoded_bytes=4096))


def test_arrays_decode_as_views_of_the_frame():
    img = np.arange(224 * 224 * 3, dtype=np.uint32).astype(np.uint8).reshape(224, 224, 3)
    frame = packb({"observation.images.top": img, "big": np.zeros((300, 2), np.int64), "s": np.float32(2)})
    out = unpackb(frame)
    raw = np.frombuffer(frame, np.uint8)
    for key in ("observation.images.top", "big"):
        assert np.shares_memory(out[key], raw), key  # zero-copy: no second copy of the pixels
        assert not out[key].flags.writeable
    np.testing.assert_array_equal(out["observation.images.top"], img)
    assert out["big"].shape == (300, 2) and out["s"] == np.float32(2)


def test_a_hostile_client_never_stalls_a_good_one():
    server = serve()
    hostile_frame = packb(HOSTILE["empty_maps"](6_000_000))
    stop = threading.Event()
    hostile_replies: list = []

    def attack() -> None:
        with connect(server.url, max_size=None, compression=None) as ws:
            ws.recv(timeout=10)
            while not stop.is_set():
                hostile_replies.append(ask(ws, hostile_frame))

    attacker = threading.Thread(target=attack, daemon=True)
    try:
        with connect(server.url, max_size=None, compression=None) as good:
            good.recv(timeout=10)
            ask(good, packb(obs()))
            attacker.start()
            time.sleep(0.3)
            worst = 0.0
            for _ in range(10):
                t0 = time.perf_counter()
                reply = ask(good, packb(obs()))
                worst = max(worst, time.perf_counter() - t0)
                assert unpackb(reply)["actions"].shape == (10, 14)
    finally:
        stop.set()
        attacker.join(30)
        server.stop()
    assert hostile_replies and all(isinstance(r, str) and "elements" in r for r in hostile_replies)
    assert worst < 1.0, worst  # was 3-50 s per hostile frame with decoding on the event loop


@pytest.mark.parametrize("extra, key", [
    ({"observation.environment_state": np.full(4, np.nan, np.float32)}, "observation.environment_state"),
    ({"observation.environment_state": np.array([1.0, np.inf], np.float64)}, "observation.environment_state"),
    ({"observation.state": np.full(14, 1e300, np.float64)}, "observation.state"),  # finite f64, inf as f32
    ({"prefix": np.full((2, 14), 1e300, np.float64)}, "prefix"),
])
def test_non_finite_inputs_after_the_cast_are_refused(extra, key):
    server = serve()
    try:
        with connect(server.url, max_size=None) as ws:
            ws.recv(timeout=10)
            reply = ask(ws, packb(obs(**extra)))
    finally:
        server.stop()
    assert isinstance(reply, str) and reply.startswith("bad request") and key in reply and "NaN or inf" in reply


def test_non_finite_actions_are_never_sent():
    chunks = np.zeros((2, 10, 14), np.float32)
    chunks[1, 3, 5] = np.nan
    server = serve(ReplayPolicy(chunks))
    try:
        with connect(server.url, max_size=None) as ws:
            ws.recv(timeout=10)
            first, second = ask(ws, packb(obs())), ask(ws, packb(obs()))
    finally:
        server.stop()
    assert np.isfinite(unpackb(first)["actions"]).all()
    assert isinstance(second, str) and second.startswith("policy error") and "not sent" in second


def test_huge_but_finite_inputs_never_yield_non_finite_actions(tiny_checkpoint):
    from chi0.policy import load_policy

    server = serve(load_policy(tiny_checkpoint, seed=0))
    try:
        with connect(server.url, max_size=None) as ws:
            ws.recv(timeout=10)
            for value in (1e30, -3e38, 1e20):
                reply = ask(ws, packb(obs(**{"observation.state": np.full(14, value, np.float32)})))
                if not isinstance(reply, str):
                    assert np.isfinite(unpackb(reply)["actions"]).all()
    finally:
        server.stop()


def test_idle_connection_is_closed_with_a_logged_reason(caplog):
    server = serve(idle_timeout_s=0.3)
    try:
        with caplog.at_level(logging.WARNING, logger="chi0.deploy.serve.server"):
            with connect(server.url) as ws:
                ws.recv(timeout=10)
                t0 = time.perf_counter()
                with pytest.raises(ConnectionClosed) as closed:
                    ws.recv(timeout=10)
                assert time.perf_counter() - t0 < 3.0
                assert "idle" in closed.value.rcvd.reason
            with connect(server.url) as ws:  # an active client is not idle
                ws.recv(timeout=10)
                for _ in range(6):
                    time.sleep(0.1)
                    ask(ws, packb(obs()))
    finally:
        server.stop()
    assert server.closed_reasons.get("idle") == 1
    assert any("limit: idle" in r.getMessage() for r in caplog.records)


def _half_sent_frame(url: str, declared: int, sent: int) -> socket.socket:
    """A websocket handshake, then a binary frame header declaring `declared` bytes and only `sent` of them."""
    host, port = url.removeprefix("ws://").split(":")
    sock = socket.create_connection((host, int(port)))
    sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    sock.recv(65536)  # 101 + metadata
    sock.sendall(b"\x82\xff" + struct.pack(">Q", declared) + b"\x00\x00\x00\x00" + b"\x00" * sent)
    return sock


def test_half_sent_frame_is_closed_after_the_frame_timeout():
    server = serve(frame_timeout_s=0.4, idle_timeout_s=None)
    try:
        sock = _half_sent_frame(server.url, declared=4 << 20, sent=1 << 20)
        sock.settimeout(5.0)
        t0 = time.perf_counter()
        data = b""
        try:
            while chunk := sock.recv(65536):  # until the server closes
                data += chunk
        except (ConnectionResetError, TimeoutError):
            pass
        elapsed = time.perf_counter() - t0
        sock.close()
    finally:
        server.stop()
    assert elapsed < 4.0, elapsed
    assert server.closed_reasons.get("frame") == 1


def test_keepalive_pings_are_not_an_incomplete_request():
    """openpi's client pings every 20 s while idle; a complete ping frame must not start the frame timeout."""
    server = serve(frame_timeout_s=0.3, idle_timeout_s=None)
    try:
        with connect(server.url, ping_interval=0.05, ping_timeout=5) as ws:
            ws.recv(timeout=10)
            time.sleep(1.2)  # 20+ pings, four frame timeouts
            assert unpackb(ask(ws, packb(obs())))["actions"].shape == (10, 14)
    finally:
        server.stop()
    assert "frame" not in server.closed_reasons


def test_connection_cap_refuses_with_503_and_frees_on_close():
    server = serve(max_connections=2)
    try:
        with connect(server.url) as a, connect(server.url):
            with pytest.raises(InvalidStatus) as refused:
                connect(server.url)
            assert refused.value.response.status_code == 503
            a.close()
            time.sleep(0.2)
            with connect(server.url) as c:  # a slot freed up
                c.recv(timeout=10)
                assert unpackb(ask(c, packb(obs())))["actions"].shape == (10, 14)
    finally:
        server.stop()
    assert server.closed_reasons.get("max_connections") == 1
