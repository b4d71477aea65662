"""`chi0 serve`: any `Policy` behind openpi's websocket protocol.

Protocol (as openpi's `WebsocketPolicyServer`, so `openpi_client.WebsocketClientPolicy` works):
on connect the server sends its metadata (msgpack); every binary frame from the client is an
observation dict; every answer is a msgpack dict with `actions` (float32 `[H, A]`) and
`server_timing` (`infer_ms`, `prev_total_ms`). An error is answered with a text frame.

Where chi0 is stricter than openpi: it binds to loopback unless told otherwise, checks an optional
API key from the `Authorization: Api-Key <key>` header (401 at the handshake), caps message size
(websockets closes oversized frames with 1009), validates every observation against the policy's
metadata, and a bad request only costs that request: the connection stays open and other clients
are never affected. Policy calls run one at a time on a worker thread, so the event loop keeps
answering health checks and handshakes while a chunk computes. Only bounded work runs on the loop:
decoding and validating a frame of at most `inline_max_bytes` within `inline_max_elements` elements
(an observation costs microseconds; a thread hand-off costs more), and a policy measured fast
(`inline_policy_ms`) while the worker is idle. Larger or element-heavy frames are decoded on the
worker under the full limits, so no request can hold the loop. A connection sends the same layout
every time; its previous frame's layout (`codec.FrameLayout`) lets the next one skip the msgpack walk.

Hostile or careless clients are bounded (see `ServerConfig`): decoding stops at the first crossed
element/depth/byte limit (`chi0.deploy.serve.codec.DecodeLimits`), every numeric input is checked for
NaN/inf after the cast to the policy's dtype and every action chunk before it is sent (a text
error frame instead), and connections are closed — with the reason logged — when idle, when a
frame stays incomplete, or refused (HTTP 503) beyond a connection cap. A frame announced larger
than the size limit is answered with close 1009 and never read: the connection stops being read
and is dropped a second later (reading and discarding an attacker's 31 MiB bombs cost the CPU the
policy needs).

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
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from chi0 import __version__
from chi0.deploy.serve.codec import DecodeError, DecodeLimitError, DecodeLimits, FrameLayout, packb, unpackb
from chi0.deploy.serve.guard import GuardedConnection, Worker, watchdog
from chi0.deploy.serve.requests import (
    ObservationPlan,
    PolicyOutputError,
    RequestError,
    check_actions,
    check_finite_inputs,
    normalize_observation,
    plan_observation,
)
from chi0.utils import get_logger

__all__ = ["PolicyServer", "RequestError", "ServerConfig", "metadata_dict"]

log = get_logger(__name__)


@dataclass(frozen=True)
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
    inline_max_bytes: int = 1024 * 1024
    """Frames up to this size are decoded and validated on the event loop, within `inline_max_elements`
    (a thread hand-off costs more than decoding an observation); larger frames, and frames that
    cross that budget, are decoded on the worker thread under the full limits. 0: never inline."""
    inline_max_elements: int = 256
    """Element budget of an inline decode: bounds how long any one frame can hold the event loop
    (an observation has a few dozen elements)."""
    inline_policy_ms: float = 1.0
    """Run the policy on the event loop, saving two thread hand-offs, when each of its last
    `INLINE_POLICY_CALLS` calls took under this many milliseconds and the worker is idle (a replay
    or scripted policy); a slower call sends the next ones back to the worker. 0: never."""

    def decode_limits(self) -> DecodeLimits:
        return DecodeLimits(max_depth=self.max_depth, max_elements=self.max_elements,
                            max_decoded_bytes=self.max_decoded_bytes)

    def inline_decode_limits(self) -> DecodeLimits:
        return DecodeLimits(max_depth=self.max_depth, max_elements=min(self.max_elements, self.inline_max_elements),
                            max_decoded_bytes=min(self.max_decoded_bytes, self.inline_max_bytes))


INLINE_POLICY_CALLS = 16
"""How many consecutive fast policy calls make a policy count as fast enough to run inline."""


def metadata_dict(policy: Any) -> dict[str, Any]:
    """What the server sends on connect: the policy's metadata plus protocol facts."""
    meta = policy.metadata
    out = asdict(meta) if hasattr(meta, "__dataclass_fields__") else dict(meta)
    out["cameras"] = list(out.get("cameras") or ())
    out["server"] = "chi0"
    out["chi0_version"] = __version__
    out["accepts_prefix"] = True
    return out


class _RequestCache:
    """Per connection: its previous frame's layout and the observation plan made for that layout.
    Used by one request at a time (the connection's handler awaits each), on the loop or the worker."""

    __slots__ = ("layout", "plan")

    def __init__(self) -> None:
        self.layout = FrameLayout()
        self.plan: ObservationPlan | None = None



class PolicyServer:
    """Serve one policy over openpi's websocket protocol (asyncio; one request computed at a time)."""

    def __init__(self, policy: Any, config: ServerConfig | None = None) -> None:
        self.policy = policy
        self.config = config or ServerConfig()
        self.metadata = metadata_dict(policy)
        self._packed_metadata = packb(self.metadata)
        self._limits = self.config.decode_limits()
        self._inline_limits = self.config.inline_decode_limits()
        self._policy_ms: deque[float] = deque(maxlen=INLINE_POLICY_CALLS)
        """Durations of the latest policy calls: whether the policy is fast enough to run inline."""
        self._server: Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._worker: Worker | None = None
        self._connection_type = type("_Connection", (GuardedConnection,), {"open_count": 0, "on_limit": self._closed})
        self.requests = 0
        self.errors = 0
        self.closed_reasons: dict[str, int] = {}
        """How many connections each limit closed or refused ("idle", "frame", "max_connections",
        "message_size")."""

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

    # -- one request ---------------------------------------------------------------------------------
    # A request is decoded + validated (`_prepare`), then the policy runs and the reply is encoded
    # (`_infer`). Small frames are prepared on the event loop under a tight element budget; large
    # ones, and slow policies, go to the worker thread (see `_handle`). Every failure becomes a text
    # frame, wherever it happens: `_guard`.
    def _guard(self, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except Exception as exc:  # a bad request, or the policy failed on this one; the server lives on
            return self._error_reply(exc)

    def _error_reply(self, exc: Exception) -> str:
        self.errors += 1
        if isinstance(exc, DecodeError | RequestError):
            return f"bad request: {exc}"
        if isinstance(exc, PolicyOutputError):
            log.warning("%s", exc)
            return f"policy error: {exc}"
        log.error("policy error", exc_info=exc)
        return f"policy error: {type(exc).__name__}: {exc}"

    def _prepare(self, frame: bytes | str, limits: DecodeLimits,
                 cache: _RequestCache | None) -> tuple[dict[str, Any], dict[str, Any]]:
        if isinstance(frame, str):
            raise RequestError("expected a binary msgpack frame, got a text frame")
        if cache is None:
            obs, kwargs = normalize_observation(unpackb(frame, limits=limits), self.policy.metadata)
        else:
            hits = cache.layout.hits
            msg = unpackb(frame, limits=limits, layout=cache.layout)
            if cache.layout.hits == hits:  # decoded in full: the layout (if any) is this frame's now
                cache.plan = None
            if cache.plan is None:
                cache.plan = plan_observation(msg, self.policy.metadata)
            obs, kwargs = cache.plan.apply(msg)
        check_finite_inputs(obs, kwargs)
        return obs, kwargs

    def _infer(self, obs: dict[str, Any], kwargs: dict[str, Any], prev_total: float | None) -> bytes:
        t0 = time.monotonic()
        try:
            chunk = self.policy.predict_chunk(obs, **kwargs)
        finally:
            self._policy_ms.append((time.monotonic() - t0) * 1000.0)
        actions = check_actions(chunk)
        timing = {"infer_ms": self._policy_ms[-1]}
        if prev_total is not None:
            timing["prev_total_ms"] = prev_total * 1000.0
        return packb({"actions": actions, "server_timing": timing})

    def _answer(self, frame: bytes | str, prev_total: float | None, cache: _RequestCache | None = None) -> bytes | str:
        """The whole request on the calling thread (the worker's path), under the full limits."""
        return self._guard(lambda: self._infer(*self._prepare(frame, self._limits, cache), prev_total))

    def _policy_is_fast(self) -> bool:
        limit = self.config.inline_policy_ms
        return bool(limit) and len(self._policy_ms) == INLINE_POLICY_CALLS and max(self._policy_ms) < limit

    async def _handle(self, frame: bytes | str, prev_total: float | None, cache: _RequestCache) -> bytes | str:
        """Answer one request, keeping what can be long or large off the event loop.

        On the loop: decoding a frame of at most `inline_max_bytes` within `inline_max_elements`
        elements (bounded work: microseconds for an observation), and a policy measured fast while
        the worker is idle (so policy calls never overlap). Everything else — a frame too large or
        with too many elements for that budget, any policy not known to be fast — runs on the worker.
        `cache` holds the connection's previous frame layout and observation plan: a frame laid out
        like it is decoded and normalised without walking or re-checking its structure.
        """
        assert self._worker is not None
        cfg = self.config
        if not (isinstance(frame, bytes) and len(frame) <= cfg.inline_max_bytes):
            return await self._worker.submit(lambda: self._answer(frame, prev_total, cache))
        try:
            prepared = self._prepare(frame, self._inline_limits, cache)
        except DecodeLimitError as exc:
            if self._inline_limits == self._limits:  # the full limits were crossed: final
                return self._error_reply(exc)
            return await self._worker.submit(lambda: self._answer(frame, prev_total, cache))
        except Exception as exc:  # malformed or invalid: answered as the worker would
            return self._error_reply(exc)
        if self._worker.pending == 0 and self._policy_is_fast():
            return self._guard(lambda: self._infer(*prepared, prev_total))
        return await self._worker.submit(lambda: self._guard(lambda: self._infer(*prepared, prev_total)))

    # -- one connection ----------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        assert self._worker is not None
        guarded = ws if isinstance(ws, GuardedConnection) else None
        busy = [False]
        dog = None
        if guarded is not None:
            dog = asyncio.ensure_future(watchdog(guarded, busy, idle_s=self.config.idle_timeout_s,
                                                 frame_s=self.config.frame_timeout_s, closed=self._closed))
        try:
            await ws.send(self._packed_metadata)
            prev_total: float | None = None
            cache = _RequestCache()
            while True:
                try:
                    frame = await ws.recv()
                except ConnectionClosed:
                    return
                start = time.monotonic()
                busy[0] = True
                reply = await self._handle(frame, prev_total, cache)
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
            if dog is not None:
                dog.cancel()

    # -- lifecycle -------------------------------------------------------------------------------
    async def _start(self) -> Server:
        self._worker = Worker()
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
