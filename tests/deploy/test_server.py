"""`chi0 serve` speaks openpi's protocol: the real openpi-client gets correct actions; bad input is survived."""

from __future__ import annotations

import urllib.request

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from chi0.deploy.serve.client import WebsocketPolicy
from chi0.deploy.serve.codec import packb, unpackb
from chi0.deploy.serve.server import PolicyServer, ServerConfig
from chi0.policy.scripted import ReplayPolicy

openpi_ws = pytest.importorskip("openpi_client.websocket_client_policy")
# openpi-client 0.1.2 uses websockets' pre-17.1 connect() style; not our code
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")
openpi_msgpack = pytest.importorskip("openpi_client.msgpack_numpy")


def obs(value: float = 0.1) -> dict:
    return {"observation.state": np.full(14, value, np.float32), "task": "transfer the cube"}


def serve(policy, **cfg) -> PolicyServer:
    return PolicyServer(policy, ServerConfig(host="127.0.0.1", port=0, **cfg)).start()


@pytest.fixture(scope="module")
def ckpt_server(tiny_checkpoint):
    from chi0.policy import load_policy

    server = serve(load_policy(tiny_checkpoint, seed=7), max_message_bytes=256 * 1024)
    yield server
    server.stop()


def test_openpi_client_gets_the_policys_actions(tiny_checkpoint):
    from chi0.policy import load_policy

    server = serve(load_policy(tiny_checkpoint, seed=3))
    try:
        client = openpi_ws.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        meta = client.get_server_metadata()
        assert meta["action_dim"] == 14 and meta["chunk_length"] == 10 and meta["server"] == "chi0"
        reply = client.infer(obs(0.1))
        # openpi-style keys are accepted too (state / prompt)
        reply2 = client.infer({"state": np.full(14, 0.2, np.float32), "prompt": "transfer the cube"})
    finally:
        server.stop()
    local = load_policy(tiny_checkpoint, seed=3)  # same seed, same call order -> same samples
    np.testing.assert_allclose(reply["actions"], local.predict_chunk(obs(0.1)), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(reply2["actions"], local.predict_chunk(obs(0.2)), rtol=1e-5, atol=1e-6)
    assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (10, 14)
    assert reply["server_timing"]["infer_ms"] > 0 and "prev_total_ms" in reply2["server_timing"]


def test_codec_is_byte_compatible_with_openpi():
    msg = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(5), "c": [1, "x", {"d": np.bool_(True)}]}
    assert packb(msg) == openpi_msgpack.packb(msg)
    back = unpackb(openpi_msgpack.packb(msg))
    np.testing.assert_array_equal(back["a"], msg["a"])
    assert back["b"] == 5 and back["b"].dtype == np.int64


def test_healthz(ckpt_server):
    with urllib.request.urlopen(f"http://127.0.0.1:{ckpt_server.port}/healthz", timeout=5) as r:
        assert r.status == 200 and r.read() == b"OK\n"


def test_api_key_enforced(tiny_checkpoint):
    server = serve(ReplayPolicy(np.ones((1, 4, 14))), api_key="s3cret")
    try:
        good = openpi_ws.WebsocketClientPolicy(host="127.0.0.1", port=server.port, api_key="s3cret")
        assert good.infer(obs())["actions"].shape == (4, 14)
        for key in ("wrong", None):
            with pytest.raises(InvalidStatus) as info:
                openpi_ws.WebsocketClientPolicy(host="127.0.0.1", port=server.port, api_key=key)
            assert info.value.response.status_code == 401
        with pytest.raises(PermissionError, match="API key"):
            WebsocketPolicy(server.url, api_key="nope")
        assert WebsocketPolicy(server.url, api_key="s3cret").predict_chunk(obs()).shape == (4, 14)
        # health checks need no key (load balancers)
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as r:
            assert r.status == 200
    finally:
        server.stop()


def test_chi0_client_sends_rtc_prefix_and_indicator():
    policy = ReplayPolicy(np.arange(2 * 5 * 14, dtype=np.float32).reshape(2, 5, 14))
    server = serve(policy)
    try:
        client = WebsocketPolicy(server.url)
        assert client.metadata.action_dim == 14 and client.metadata.chunk_length == 5
        prefix = np.full((3, 14), 0.5, np.float32)
        chunk = client.predict_chunk(obs(), prefix=prefix, delay=2, indicator="positive")
        np.testing.assert_array_equal(chunk, policy.chunks[0])
        bad = obs()
        bad["observation.state"] = np.zeros((2, 7), np.float32)
        from chi0.deploy.serve.client import ServerError

        with pytest.raises(ServerError, match=r"observation.state: expected 1 dimensions"):
            client.predict_chunk(bad)
        np.testing.assert_array_equal(client.predict_chunk(obs()), policy.chunks[1])  # same connection lives on
    finally:
        server.stop()
    np.testing.assert_array_equal(policy.calls[0]["prefix"], prefix)
    assert policy.calls[0]["delay"] == 2 and policy.calls[0]["indicator"] == "positive"


def _ask(ws, payload) -> object:
    ws.send(payload)
    return ws.recv(timeout=10)


def _assert_still_serving(port: int) -> None:
    client = openpi_ws.WebsocketClientPolicy(host="127.0.0.1", port=port)
    assert client.infer(obs())["actions"].shape == (10, 14)


@pytest.mark.parametrize(
    ("payload", "expect"),
    [
        (b"\xc1\xff\x00garbage", "malformed msgpack"),
        ("a text frame", "binary"),
        (packb([1, 2, 3]), "expected a map"),
        (packb({"task": "x"}), "observation.state: missing"),
        (packb({"observation.state": np.zeros(13, np.float32)}), "expected shape [14]"),
        (packb({"observation.state": "fourteen"}), "expected a numpy array"),
        (packb({"observation.state": np.full(14, np.nan, np.float32)}), "NaN"),
        (packb({"observation.state": np.zeros(14, np.float32), "prefix": np.zeros((3, 2))}), "prefix"),
        (packb({"observation.state": np.zeros(14, np.float32), "delay": -1}), "delay"),
        (packb({"observation.state": np.zeros(14, np.float32), "indicator": "great"}), "indicator"),
        (packb({"observation.state": np.zeros(14, np.float32), "task": 5}), "task"),
        (msgpack.packb({"observation.state": {b"__ndarray__": True, b"data": b"\x00" * 7, b"dtype": "<f4",
                                              b"shape": [14]}}), "needs 56 bytes"),
        (msgpack.packb({"observation.state": {b"__ndarray__": True, b"data": b"", b"dtype": "|O",
                                              b"shape": [0]}}), "not allowed"),
        (packb({"observation.state": np.zeros(14, np.float32), "observation.images.top": np.zeros((4, 4), np.uint8)}),
         "observation.images.top"),
    ],
)
def test_bad_requests_get_clear_errors(ckpt_server, payload, expect):
    with connect(ckpt_server.url, max_size=None) as ws, connect(ckpt_server.url, max_size=None) as other:
        unpackb(ws.recv(timeout=10))  # metadata
        other.recv(timeout=10)
        reply = _ask(ws, payload)
        assert isinstance(reply, str) and reply.startswith("bad request") and expect in reply, reply
        good = unpackb(_ask(ws, packb(obs())))  # the same connection keeps working
        assert good["actions"].shape == (10, 14)
        assert unpackb(_ask(other, packb(obs())))["actions"].shape == (10, 14)  # and so do others


def test_oversized_message_closes_only_that_connection(ckpt_server):
    with connect(ckpt_server.url, max_size=None) as ws:
        ws.recv(timeout=10)
        ws.send(b"\x00" * (300 * 1024))
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009  # message too big
    _assert_still_serving(ckpt_server.port)


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8) | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8) | st.binary(max_size=4),
                                                                       children, max_size=4),
    max_leaves=12,
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.one_of(st.binary(max_size=64), json_like.map(lambda v: msgpack.packb(v, use_bin_type=True)),
                      st.dictionaries(st.sampled_from(["observation.state", "state", "images", "prefix", "delay",
                                                       "indicator", "prompt", "task", "__ndarray__"]),
                                      json_like, max_size=4).map(lambda v: msgpack.packb(v, use_bin_type=True))))
def test_fuzzed_requests_never_take_the_server_down(ckpt_server, junk):
    with connect(ckpt_server.url, max_size=None) as ws:
        ws.recv(timeout=10)
        reply = _ask(ws, junk)
        if isinstance(reply, bytes):  # junk that happens to be a valid observation gets actions
            assert unpackb(reply)["actions"].shape == (10, 14)
        else:
            assert reply.startswith(("bad request", "policy error"))
        assert isinstance(_ask(ws, packb(obs())), bytes)
