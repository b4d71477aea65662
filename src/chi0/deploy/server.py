"""`chi0 serve`: any `Policy` behind openpi's websocket protocol.

Protocol (as openpi's `WebsocketPolicyServer`, so `openpi_client.WebsocketClientPolicy` works):
on connect the server sends its metadata (msgpack); every binary frame from the client is an
observation dict; every answer is a msgpack dict with `actions` (float32 `[H, A]`) and
`server_timing` (`infer_ms`, `prev_total_ms`). An error is answered with a text frame.

Where chi0 is stricter than openpi: it binds to loopback unless told otherwise, checks an optional
API key from the `Authorization: Api-Key <key>` header (401 at the handshake), caps message size
(websockets closes oversized frames with 1009), validates every observation against the policy's
metadata, and a bad request only costs that request: the connection stays open and other clients
are never affected. Policy calls run one at a time in a worker thread so the event loop keeps
answering health checks and handshakes while a chunk computes.

Observations may use LeRobot keys (`observation.state`, `observation.images.<cam>`, `task`) or
openpi's (`state`, `images: {cam: CHW|HWC}`, `prompt`). chi0 extensions: `prefix` `[P, A]`,
`delay` (int) and `indicator` ("positive"/"negative") for real-time chunking and advantage
conditioning; openpi clients simply never send them.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from chi0 import __version__
from chi0.deploy.codec import DecodeError, packb, unpackb
from chi0.keys import IMAGE_PREFIX, camera_key
from chi0.policy.protocol import check_delay, check_indicator, check_prefix
from chi0.utils import get_logger

__all__ = ["PolicyServer", "RequestError", "ServerConfig", "normalize_observation"]

log = get_logger(__name__)


class RequestError(ValueError):
    """An observation the policy cannot be asked with (missing key, wrong shape or dtype)."""


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    max_message_bytes: int = 32 * 1024 * 1024
    """Largest accepted frame; bigger ones close that connection with code 1009 (message too big)."""


def _as_array(value: Any, key: str, *, kinds: str, ndim: int) -> np.ndarray:
    if isinstance(value, list):
        try:
            value = np.asarray(value)
        except ValueError as exc:
            raise RequestError(f"{key}: not a rectangular array ({exc})") from None
    if not isinstance(value, np.ndarray):
        raise RequestError(f"{key}: expected a numpy array, got {type(value).__name__}")
    if value.dtype.kind not in kinds:
        raise RequestError(f"{key}: dtype {value.dtype} not allowed (expected kinds {kinds!r})")
    if value.ndim != ndim:
        raise RequestError(f"{key}: expected {ndim} dimensions, got shape {list(value.shape)}")
    return value


def normalize_observation(msg: Any, metadata: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """Turn a decoded request into (LeRobot observation, predict_chunk kwargs), validating it.

    Accepts LeRobot or openpi key names; checks `observation.state` against `state_dim`, each
    metadata camera as uint8 `[H, W, 3]` (CHW is transposed), and the RTC/indicator extensions.
    """
    if not isinstance(msg, Mapping):
        raise RequestError(f"request: expected a map (observation dict), got {type(msg).__name__}")
    obs: dict[str, Any] = {}
    for key, value in msg.items():
        if not isinstance(key, str):
            raise RequestError(f"request: keys must be strings, got {key!r}")
        if key == "state":
            obs["observation.state"] = value
        elif key == "prompt":
            obs["task"] = value
        elif key == "images":
            if not isinstance(value, Mapping):
                raise RequestError(f"images: expected a map camera -> array, got {type(value).__name__}")
            for cam, img in value.items():
                obs[camera_key(cam)] = img
        elif key.startswith("observation/"):  # openpi's flat LIBERO/DROID style
            obs["observation." + key.split("/", 1)[1].replace("/", ".")] = value
        else:
            obs[key] = value
    kwargs: dict[str, Any] = {}
    state_dim = getattr(metadata, "state_dim", None)
    if "observation.state" not in obs:
        if state_dim:
            raise RequestError(f"observation.state: missing (expected float32 [{state_dim}])")
    else:
        st = _as_array(obs["observation.state"], "observation.state", kinds="biuf", ndim=1)
        if state_dim and st.shape[0] != state_dim:
            raise RequestError(f"observation.state: expected shape [{state_dim}], got {list(st.shape)}")
        if not np.isfinite(st.astype(np.float64)).all():
            raise RequestError("observation.state: contains NaN or inf")
        obs["observation.state"] = st.astype(np.float32)
    if "observation.environment_state" in obs:
        es = _as_array(obs["observation.environment_state"], "observation.environment_state", kinds="biuf", ndim=1)
        obs["observation.environment_state"] = es.astype(np.float32)
    for key in [k for k in obs if k.startswith(IMAGE_PREFIX)]:
        img = _as_array(obs[key], key, kinds="u", ndim=3)
        if img.dtype != np.uint8:
            raise RequestError(f"{key}: expected uint8, got {img.dtype}")
        if img.shape[-1] != 3 and img.shape[0] == 3:
            img = np.ascontiguousarray(img.transpose(1, 2, 0))
        if img.shape[-1] != 3:
            raise RequestError(f"{key}: expected [H, W, 3] or [3, H, W], got {list(img.shape)}")
        obs[key] = img
    for cam in getattr(metadata, "cameras", ()) or ():
        if camera_key(cam) not in obs:
            raise RequestError(f"observation.images.{cam}: missing (the policy uses camera {cam!r})")
    task = obs.get("task", "")
    if not isinstance(task, str):
        raise RequestError(f"task: expected a string, got {type(task).__name__}")
    obs["task"] = task
    action_dim = getattr(metadata, "action_dim", None)
    try:  # the policy layer's own checks: what the server accepts, the policy accepts
        if obs.get("prefix") is not None:
            kwargs["prefix"] = check_prefix(_as_array(obs.pop("prefix"), "prefix", kinds="biuf", ndim=2), action_dim)
        else:
            obs.pop("prefix", None)
        if "delay" in obs:
            kwargs["delay"] = check_delay(obs.pop("delay"))
        if "indicator" in obs:
            kwargs["indicator"] = check_indicator(obs.pop("indicator"))
    except RequestError:
        raise
    except ValueError as exc:
        raise RequestError(str(exc)) from None
    return obs, kwargs


def metadata_dict(policy: Any) -> dict[str, Any]:
    """What the server sends on connect: the policy's metadata plus protocol facts."""
    meta = policy.metadata
    out = asdict(meta) if hasattr(meta, "__dataclass_fields__") else dict(meta)
    out["cameras"] = list(out.get("cameras") or ())
    out["server"] = "chi0"
    out["chi0_version"] = __version__
    out["accepts_prefix"] = True
    return out


class PolicyServer:
    """Serve one policy over openpi's websocket protocol (asyncio; one policy call at a time)."""

    def __init__(self, policy: Any, config: ServerConfig | None = None) -> None:
        self.policy = policy
        self.config = config or ServerConfig()
        self.metadata = metadata_dict(policy)
        self._packed_metadata = packb(self.metadata)
        self._server: Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._policy_lock: asyncio.Lock | None = None
        self.requests = 0
        self.errors = 0

    # -- HTTP stage: health check and API key ---------------------------------------------------
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        key = self.config.api_key
        if key:
            header = request.headers.get("Authorization", "")
            scheme, _, given = header.partition(" ")
            if scheme != "Api-Key" or not hmac.compare_digest(given.strip().encode(), key.encode()):
                log.warning("rejected connection: missing or wrong API key")
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key (send 'Authorization: Api-Key <key>')\n"
                )
        return None

    # -- one connection ----------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        assert self._policy_lock is not None
        await ws.send(self._packed_metadata)
        prev_total: float | None = None
        while True:
            try:
                frame = await ws.recv()
            except ConnectionClosed:
                return
            start = time.monotonic()
            try:
                if isinstance(frame, str):
                    raise RequestError("expected a binary msgpack frame, got a text frame")
                obs, kwargs = normalize_observation(unpackb(frame), self.policy.metadata)
                async with self._policy_lock:
                    t0 = time.monotonic()
                    chunk = await asyncio.to_thread(self.policy.predict_chunk, obs, **kwargs)
                    infer_s = time.monotonic() - t0
                actions = np.asarray(chunk, dtype=np.float32)
                if actions.ndim != 2:
                    raise RuntimeError(f"policy returned actions of shape {list(actions.shape)}, expected [H, A]")
                timing = {"infer_ms": infer_s * 1000.0}
                if prev_total is not None:
                    timing["prev_total_ms"] = prev_total * 1000.0
                reply = packb({"actions": actions, "server_timing": timing})
            except (DecodeError, RequestError) as exc:
                self.errors += 1
                reply = f"bad request: {exc}"
            except Exception as exc:  # the policy failed on this request; the server lives on
                self.errors += 1
                log.exception("policy error")
                reply = f"policy error: {type(exc).__name__}: {exc}"
            self.requests += 1
            try:
                await ws.send(reply)
            except ConnectionClosed:
                return
            prev_total = time.monotonic() - start

    # -- lifecycle -------------------------------------------------------------------------------
    async def _start(self) -> Server:
        self._policy_lock = asyncio.Lock()
        self._server = await serve(
            self._handler,
            self.config.host,
            self.config.port,
            process_request=self._process_request,
            max_size=self.config.max_message_bytes,
            compression=None,
            ping_interval=None,
        )
        return self._server

    @property
    def port(self) -> int:
        """The bound port (useful with port 0)."""
        if self._server is None:
            raise RuntimeError("server not started")
        return int(next(iter(self._server.sockets)).getsockname()[1])

    @property
    def url(self) -> str:
        return f"ws://{self.config.host}:{self.port}"

    async def serve_forever(self) -> None:
        server = await self._start()
        log.info("serving policy on %s", self.url)
        await server.serve_forever()

    def start(self) -> PolicyServer:
        """Run in a background thread (tests, benchmarks, in-process deploys); returns once listening."""
        ready = threading.Event()
        failure: list[BaseException] = []

        def main() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                loop.run_until_complete(self._start())
            except BaseException as exc:
                failure.append(exc)
                ready.set()
                loop.close()
                return
            ready.set()
            try:
                loop.run_until_complete(self._server.wait_closed())  # type: ignore[union-attr]
            finally:
                loop.close()

        self._thread = threading.Thread(target=main, name="chi0-serve", daemon=True)
        self._thread.start()
        ready.wait(10.0)
        if failure:
            raise failure[0]
        return self

    def stop(self) -> None:
        """Close the listening socket and every connection (what a killed server looks like to clients)."""
        if self._loop is None or self._server is None:
            return
        server, loop = self._server, self._loop

        async def close() -> None:
            server.close(close_connections=True)
            await server.wait_closed()

        if loop.is_running():
            asyncio.run_coroutine_threadsafe(close(), loop).result(timeout=10.0)
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self._server = None
        self._loop = None

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
