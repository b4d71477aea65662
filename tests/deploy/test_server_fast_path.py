"""The server's fast path (issue 17 leftovers): observations decoded inline on the event loop and
from the connection's previous frame layout, a fast policy run inline, a slow one and large or
element-heavy frames kept on the worker thread; oversized frames are never read."""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from chi0.deploy.serve.codec import DecodeLimitError, DecodeLimits, FrameLayout, packb, unpackb

from .test_server_hardening import ask, serve


def observation(state: float = 0.1, *, task: str = "t", cams: int = 3, size: int = 32) -> dict:
    rng = np.random.default_rng(int(state * 1000) % 2**32)
    obs = {"observation.state": np.full(14, state, np.float32), "task": task}
    for i in range(cams):
        obs[f"observation.images.cam{i}"] = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
    return obs


def test_layout_decodes_the_next_frame_like_a_full_decode():
    layout = FrameLayout()
    first = packb(observation(0.1))
    assert layout.hits == 0
    np.testing.assert_equal(unpackb(first, layout=layout), unpackb(first))
    second = packb(observation(0.7))  # same structure, other pixels and state
    out = unpackb(second, layout=layout)
    assert layout.hits == 1
    full = unpackb(second)
    assert out.keys() == full.keys()
    for key in full:
        np.testing.assert_array_equal(out[key], full[key])
    raw = np.frombuffer(second, np.uint8)
    assert np.shares_memory(out["observation.images.cam0"], raw)  # views of the new frame, not the old one
    assert not out["observation.state"].flags.writeable


@pytest.mark.parametrize("other", [
    {"task": "u"},  # same length, one header byte differs
    {"task": "longer task"},
    {"size": 16},  # other shapes
    {"cams": 2},
])
def test_a_frame_laid_out_differently_is_decoded_in_full(other):
    layout = FrameLayout()
    unpackb(packb(observation(0.1)), layout=layout)
    frame = packb(observation(0.2, **other))
    out = unpackb(frame, layout=layout)
    assert layout.hits == 0
    assert out["task"] == other.get("task", "t") and len(out) == 1 + 1 + other.get("cams", 3)
    assert out["observation.images.cam0"].shape[0] == other.get("size", 32)


def test_layout_is_not_reused_under_other_limits():
    layout = FrameLayout()
    frame = packb({"a": list(range(40)), "s": np.zeros(3, np.float32)})
    unpackb(frame, layout=layout)
    with pytest.raises(DecodeLimitError, match="more than 20 elements"):  # the tighter limit still applies
        unpackb(frame, layout=layout, limits=DecodeLimits(max_elements=20))


@pytest.mark.parametrize("openpi", [False, True])
def test_reused_layout_and_plan_still_check_every_value(openpi):
    """Frames laid out alike skip the structural checks, never the value checks: NaN/inf in the
    state, a CHW image still transposed from the new pixels, a new prefix checked."""
    server = serve()
    try:
        with connect(server.url, max_size=None) as ws:
            ws.recv(timeout=10)

            def request(state: float, pixel: int) -> bytes:
                img = np.full((3, 8, 8), pixel, np.uint8)  # CHW: transposed by the server
                if openpi:
                    msg = {"state": np.full(14, state, np.float64), "images": {"top": img}, "prompt": "p"}
                else:
                    msg = {"observation.state": np.full(14, state, np.float64), "observation.images.top": img,
                           "task": "p", "prefix": np.full((2, 14), pixel / 10, np.float32), "delay": 2}
                return packb(msg)

            seen = []
            orig = server.policy.predict_chunk

            def spy(obs, **kw):
                seen.append((obs["observation.state"].copy(), obs["observation.images.top"].copy(), kw))
                return orig(obs, **kw)

            server.policy.predict_chunk = spy
            for i in range(5):
                assert not isinstance(ask(ws, request(0.1 * i, i)), str)
            for bad in (np.nan, np.inf, 1e300):  # 1e300: finite float64, inf as float32
                reply = ask(ws, request(bad, 7))
                assert isinstance(reply, str) and "observation.state" in reply and "NaN or inf" in reply, reply
            assert not isinstance(ask(ws, request(0.9, 9)), str)  # and the connection goes on
            if not openpi:
                bad_prefix = packb({**unpackb(request(0.5, 5)), "prefix": np.full((2, 14), np.inf, np.float32)})
                assert "prefix" in ask(ws, bad_prefix)
    finally:
        server.stop()
    assert len(seen) == 6
    for i, (state, img, kw) in enumerate(seen):
        value, pixel = (0.1 * i, i) if i < 5 else (0.9, 9)
        assert state.dtype == np.float32 and np.allclose(state, value) and state.flags.writeable
        assert img.shape == (8, 8, 3) and (img == pixel).all()
        if not openpi:
            assert kw["delay"] == 2 and np.allclose(kw["prefix"], pixel / 10)


def test_fast_policy_runs_inline_and_a_slow_one_on_the_worker():
    server = serve()
    try:
        with connect(server.url, max_size=None) as ws:
            ws.recv(timeout=10)
            threads = set()
            orig = server.policy.predict_chunk

            def spy(*a, **k):
                threads.add(threading.current_thread().name)
                return orig(*a, **k)

            server.policy.predict_chunk = spy
            for i in range(40):
                assert unpackb(ask(ws, packb(observation(i / 40))))["actions"].shape == (10, 14)
            # the first calls run on the worker; once measured fast, on the event loop thread
            assert threads == {"chi0-serve-worker", "chi0-serve"}, threads

            def slow(*a, **k):
                threads.add(threading.current_thread().name)
                time.sleep(0.005)
                return orig(*a, **k)

            server.policy.predict_chunk = slow
            threads.clear()
            ask(ws, packb(observation(0.5)))  # this one ran inline, was measured slow...
            threads.clear()
            for _ in range(3):
                ask(ws, packb(observation(0.5)))
            assert threads == {"chi0-serve-worker"}  # ...so the next ones are off the loop again
    finally:
        server.stop()


def test_element_heavy_and_large_frames_are_decoded_off_the_loop():
    server = serve(inline_max_bytes=64 * 1024)
    seen = []
    orig = server._answer

    def spy(frame, prev, cache=None):
        seen.append(threading.current_thread().name)
        return orig(frame, prev, cache)

    server._answer = spy
    try:
        with connect(server.url, max_size=None) as ws:
            ws.recv(timeout=10)
            heavy = packb({**observation(), "x": list(range(1000))})  # over the inline budget, under the cap
            assert unpackb(ask(ws, heavy))["actions"].shape == (10, 14)
            large = packb(observation(size=224))  # 450 kB > inline_max_bytes
            assert unpackb(ask(ws, large))["actions"].shape == (10, 14)
            bomb = packb({"x": [0] * 20_000})  # over the full cap: refused on the worker
            reply = ask(ws, bomb)
            assert isinstance(reply, str) and "more than 10000 elements" in reply
            small_bad = packb({"observation.images.top": np.zeros((4, 4, 3), np.float32)})  # refused inline
            reply = ask(ws, small_bad)
            assert isinstance(reply, str) and reply.startswith("bad request") and "observation.images.top" in reply
    finally:
        server.stop()
    assert seen == ["chi0-serve-worker"] * 3


def _raw_websocket(port: int) -> socket.socket:
    """A websocket opened by hand: no client library reading (or closing) behind the test's back."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(4096)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def test_oversized_frame_is_not_read_and_its_connection_dropped():
    """A 64 MiB frame announced to a server with a 256 kB limit: close 1009 at the header, and the
    rest is never read — the sender blocks once socket buffers fill, then the connection is reset.
    (Before: websockets read and discarded all 64 MiB, the CPU an attacker's bomb costs.)"""
    server = serve(max_message_bytes=256 * 1024)
    try:
        sock = _raw_websocket(server.port)
        size = 64 * 1024 * 1024
        sock.sendall(struct.pack("!BBQ", 0x82, 0x80 | 127, size) + b"\x00\x00\x00\x00")
        sock.settimeout(0.5)
        chunk, sent, reset = b"\x00" * (1024 * 1024), 0, False
        t0 = time.perf_counter()
        while sent < size and time.perf_counter() - t0 < 10:
            try:
                sent += sock.send(chunk)
            except TimeoutError:
                continue  # blocked: the server does not read
            except OSError:
                reset = True
                break
        sock.close()
        assert reset, f"connection still open after {sent} bytes"
        assert sent < 32 * 1024 * 1024, sent  # far from the whole frame
    finally:
        server.stop()
    assert server.closed_reasons.get("message_size") == 1
