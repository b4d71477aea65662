"""`chi0 serve`: any `Policy` behind openpi's websocket protocol.

Protocol (as openpi's `WebsocketPolicyServer`, so `openpi_client.WebsocketClientPolicy` works):
on connect the server sends its metadata (msgpack); every binary frame from the client is an
observation dict; every answer is a msgpack dict with `actions` (float32 `[H, A]`) and
`server_timing` (`infer_ms`, `prev_total_ms`). An error is answered with a text frame.

Where chi0 is stricter than openpi: it binds to loopback unless told otherwise, checks an optional
API key from the `Authorization: Api-Key <key>` header (401 at the handshake), caps message size
(websockets closes oversized frames with 1009), validates every observation against the policy's
metadata, and a bad request only costs that request: the connection stays open and other clients
are never affected. Decoding, validation, the policy call and encoding of the reply run one
request at a time in a worker thread, so the event loop keeps answering health checks and
handshakes while a chunk computes, and no request can hold the loop.

Hostile or careless clients are bounded (see `ServerConfig`): decoding stops at the first crossed
element/depth/byte limit (`chi0.deploy.codec.DecodeLimits`), every numeric input is checked for
NaN/inf after the cast to the policy's dtype and every action chunk before it is sent (a text
error frame instead), and connections are closed — with the reason logged — when idle, when a
frame stays incomplete, or refused (HTTP 503) beyond a connection cap.

Observations may use LeRobot keys (`observation.state`, `observation.images.<cam>`, `task`) or
openpi's (`state`, `images: {cam: CHW|HWC}`, `prompt`). chi0 extensions: `prefix` `[P, A]`,
`delay` (int) and `indicator` ("positive"/"negative") for real-time chunking and advantage
conditioning; openpi clients simply never send them.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from chi0 import __version__
from chi0.deploy.codec import DecodeError, DecodeLimits, packb, unpackb
from chi0.keys import IMAGE_PREFIX, camera_key
from chi0.policy.protocol import check_delay, check_indicator, check_prefix
from chi0.utils import get_logger

__all__ = ["PolicyServer", "RequestError", "ServerConfig", "check_finite_inputs", "normalize_observation"]

log = get_logger(__name__)


class RequestError(ValueError):
    """An observation the policy cannot be asked with (missing key, wrong shape or dtype)."""


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    max_message_bytes: int = 8 * 1024 * 1024
    """Largest accepted frame; bigger ones close that connection with code 1009 (message too big) as
    soon as their header arrives. The event loop receives (copies, unmasks) a frame in one piece,
    so this also bounds how long one frame can hold the loop: 8 MiB fits the reference 3-camera
    224×224 observation (452 kB) many times over; raise it for larger raw images."""
    max_elements: int = 10_000
    """Most decoded items (keys, values, list items) in one request; an observation has a few dozen."""
    max_depth: int = 32
    """Deepest nesting of maps/lists in one request."""
    max_decoded_bytes: int = 16 * 1024 * 1024
    """Most bytes one request may materialise beyond its frame (arrays are zero-copy views)."""
    idle_timeout_s: float | None = 300.0
    """Close a connection that sent no complete request for this long (None: never)."""
    frame_timeout_s: float | None = 20.0
    """Close a connection whose request started arriving but is still incomplete after this long."""
    max_connections: int = 32
    """Open connections at most (TCP level); beyond it handshakes get HTTP 503. With the frame limit
    this bounds buffered request memory to about max_connections × max_message_bytes."""

    def decode_limits(self) -> DecodeLimits:
        return DecodeLimits(max_depth=self.max_depth, max_elements=self.max_elements,
                            max_decoded_bytes=self.max_decoded_bytes)


POLICY_DTYPE = np.dtype(np.float32)
"""What numeric inputs become before the policy sees them; finiteness is checked after this cast,
because a float64 1e300 is finite but turns into inf as float32."""


class PolicyOutputError(RuntimeError):
    """The policy produced something that must not be sent (non-finite or mis-shaped actions)."""


def check_finite_inputs(obs: Mapping[str, Any], kwargs: Mapping[str, Any]) -> None:
    """Raise `RequestError` naming the key if any float input is NaN/inf as `POLICY_DTYPE`.

    Runs after `normalize_observation` (which has cast state/environment state/prefix); integer
    inputs (images) are finite by construction.
    """
    for key, value in (*obs.items(), *kwargs.items()):
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            cast = value if value.dtype == POLICY_DTYPE else value.astype(POLICY_DTYPE)
            if not np.isfinite(cast).all():
                bad = int(np.size(cast) - np.count_nonzero(np.isfinite(cast)))
                raise RequestError(f"{key}: {bad} value(s) NaN or inf as {POLICY_DTYPE} (the policy's dtype)")


def check_actions(chunk: Any) -> np.ndarray:
    """The policy's chunk as float32 `[H, A]`, or `PolicyOutputError`: nothing non-finite is ever sent."""
    actions = np.asarray(chunk, dtype=np.float32)
    if actions.ndim != 2:
        raise PolicyOutputError(f"policy returned actions of shape {list(actions.shape)}, expected [H, A]")
    if not np.isfinite(actions).all():
        bad = int(actions.size - np.count_nonzero(np.isfinite(actions)))
        raise PolicyOutputError(f"policy returned {bad} of {actions.size} action values NaN or inf; not sent")
    return actions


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


class _Worker:
    """One thread that runs request work in order; cheaper to hand work to than `asyncio.to_thread`.

    A single thread serialises policy calls (the policy is not assumed thread-safe) and keeps every
    request's CPU work — decode, validate, infer, encode — off the event loop.
    """

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue[tuple[Callable[[], Any], asyncio.AbstractEventLoop, asyncio.Future] | None]
        self._jobs = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="chi0-serve-worker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (job := self._jobs.get()) is not None:
            fn, loop, fut = job
            try:
                result, error = fn(), None
            except BaseException as exc:  # handed back to the awaiting coroutine
                result, error = None, exc
            with contextlib.suppress(RuntimeError):  # the loop closed while this ran (server stopping)
                loop.call_soon_threadsafe(_settle, fut, result, error)

    def submit(self, fn: Callable[[], Any]) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._jobs.put((fn, loop, fut))
        return fut

    def stop(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=10.0)


def _settle(fut: asyncio.Future, result: Any, error: BaseException | None) -> None:
    if fut.done():  # the awaiting handler was cancelled
        return
    if error is None:
        fut.set_result(result)
    else:
        fut.set_exception(error)


class _GuardedConnection(ServerConnection):
    """A server connection that knows when its pending request began arriving (for the frame timeout)
    and keeps the server's open-connection count (for the connection cap)."""

    open_count = 0  # replaced per server by a subclass attribute

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        type(self).open_count += 1
        self.partial_since: float | None = None
        self.last_request = time.monotonic()
        super().connection_made(transport)

    def connection_lost(self, exc: Exception | None) -> None:
        type(self).open_count -= 1
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        # Incomplete = bytes of a frame still buffered, or a fragmented message still open. Control
        # frames (keepalive pings from openpi's client) are complete on arrival and never count.
        protocol = self.protocol
        reader = getattr(protocol, "reader", None)
        pending = bool(reader is not None and len(reader.buffer)) or getattr(protocol, "current_size", None) is not None
        if not pending:
            self.partial_since = None
        elif self.partial_since is None:
            self.partial_since = time.monotonic()


class PolicyServer:
    """Serve one policy over openpi's websocket protocol (asyncio; one request computed at a time)."""

    def __init__(self, policy: Any, config: ServerConfig | None = None) -> None:
        self.policy = policy
        self.config = config or ServerConfig()
        self.metadata = metadata_dict(policy)
        self._packed_metadata = packb(self.metadata)
        self._limits = self.config.decode_limits()
        self._server: Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._worker: _Worker | None = None
        self._connection_type = type("_Connection", (_GuardedConnection,), {"open_count": 0})
        self.requests = 0
        self.errors = 0
        self.closed_reasons: dict[str, int] = {}
        """How many connections each limit closed or refused ("idle", "frame", "max_connections")."""

    # -- HTTP stage: health check, connection cap and API key --------------------------------------
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._connection_type.open_count > self.config.max_connections:
            self._closed("max_connections", connection, f"refused: {self.config.max_connections} connections open")
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"too many connections (at most {self.config.max_connections})\n")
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

    def _closed(self, reason: str, ws: ServerConnection, detail: str) -> None:
        self.closed_reasons[reason] = self.closed_reasons.get(reason, 0) + 1
        peer = getattr(ws, "remote_address", None)
        log.warning("connection %s: %s (limit: %s)", peer, detail, reason)

    # -- one request (runs on the worker thread) ------------------------------------------------------
    def _answer(self, frame: bytes | str, prev_total: float | None) -> bytes | str:
        try:
            if isinstance(frame, str):
                raise RequestError("expected a binary msgpack frame, got a text frame")
            with np.errstate(over="ignore", invalid="ignore"):  # overflow to inf is reported just below
                obs, kwargs = normalize_observation(unpackb(frame, limits=self._limits), self.policy.metadata)
            check_finite_inputs(obs, kwargs)
            t0 = time.monotonic()
            chunk = self.policy.predict_chunk(obs, **kwargs)
            infer_s = time.monotonic() - t0
            actions = check_actions(chunk)
            timing = {"infer_ms": infer_s * 1000.0}
            if prev_total is not None:
                timing["prev_total_ms"] = prev_total * 1000.0
            return packb({"actions": actions, "server_timing": timing})
        except (DecodeError, RequestError) as exc:
            self.errors += 1
            return f"bad request: {exc}"
        except PolicyOutputError as exc:
            self.errors += 1
            log.warning("%s", exc)
            return f"policy error: {exc}"
        except Exception as exc:  # the policy failed on this request; the server lives on
            self.errors += 1
            log.exception("policy error")
            return f"policy error: {type(exc).__name__}: {exc}"

    # -- one connection ----------------------------------------------------------------------------
    async def _watchdog(self, ws: _GuardedConnection, busy: list[bool]) -> None:
        """Close `ws` when it idles or leaves a request half-sent past the configured timeouts."""
        idle, frame = self.config.idle_timeout_s, self.config.frame_timeout_s
        limits = [t for t in (idle, frame) if t]
        if not limits:
            return
        poll = min(max(min(limits) / 4, 0.02), 1.0)
        while True:
            await asyncio.sleep(poll)
            if busy[0]:
                continue
            now = time.monotonic()
            if frame and ws.partial_since is not None and now - ws.partial_since > frame:
                self._closed("frame", ws, f"request incomplete after {frame:g}s; closing")
                # no closing handshake: the peer is mid-frame and could not answer one; drop the bytes now
                ws.transport.abort()
                return
            if idle and now - ws.last_request > idle:
                self._closed("idle", ws, f"no request for {idle:g}s; closing")
                await ws.close(code=1001, reason=f"idle for {idle:g}s")
                return

    async def _handler(self, ws: ServerConnection) -> None:
        assert self._worker is not None
        guarded = ws if isinstance(ws, _GuardedConnection) else None
        busy = [False]
        watchdog = asyncio.ensure_future(self._watchdog(guarded, busy)) if guarded is not None else None
        try:
            await ws.send(self._packed_metadata)
            prev_total: float | None = None
            while True:
                try:
                    frame = await ws.recv()
                except ConnectionClosed:
                    return
                start = time.monotonic()
                busy[0] = True
                reply = await self._worker.submit(lambda f=frame, p=prev_total: self._answer(f, p))
                self.requests += 1
                try:
                    await ws.send(reply)
                except ConnectionClosed:
                    return
                busy[0] = False
                if guarded is not None:
                    guarded.last_request = time.monotonic()
                prev_total = time.monotonic() - start
        finally:
            if watchdog is not None:
                watchdog.cancel()

    # -- lifecycle -------------------------------------------------------------------------------
    async def _start(self) -> Server:
        self._worker = _Worker()
        self._server = await serve(
            self._handler,
            self.config.host,
            self.config.port,
            process_request=self._process_request,
            create_connection=self._connection_type,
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
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        self._server = None
        self._loop = None

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
