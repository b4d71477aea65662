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
element/depth/byte limit (`chi0.deploy.codec.DecodeLimits`), every numeric input is checked for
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
import contextlib
import functools
import hmac
import http
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed, PayloadTooBig
from websockets.http11 import Request, Response

from chi0 import __version__
from chi0.deploy.codec import DecodeError, DecodeLimitError, DecodeLimits, FrameLayout, packb, unpackb
from chi0.keys import ENV_KEY, IMAGE_PREFIX, STATE_KEY, camera_key
from chi0.policy.protocol import check_delay, check_indicator, check_prefix
from chi0.utils import get_logger

__all__ = ["ObservationPlan", "PolicyServer", "RequestError", "ServerConfig", "check_finite_inputs",
           "normalize_observation", "plan_observation"]

log = get_logger(__name__)


class RequestError(ValueError):
    """An observation the policy cannot be asked with (missing key, wrong shape or dtype)."""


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


POLICY_DTYPE = np.dtype(np.float32)
"""What numeric inputs become before the policy sees them; finiteness is checked after this cast,
because a float64 1e300 is finite but turns into inf as float32."""


class PolicyOutputError(RuntimeError):
    """The policy produced something that must not be sent (non-finite or mis-shaped actions)."""


def to_policy_dtype(value: np.ndarray) -> np.ndarray:
    """A writeable `POLICY_DTYPE` copy; float64 beyond float32's range becomes ±inf silently here and
    is refused by `check_finite_inputs` with the key named (no RuntimeWarning in the log)."""
    if value.dtype == POLICY_DTYPE:
        return value.copy()
    with np.errstate(over="ignore", invalid="ignore"):
        return value.astype(POLICY_DTYPE)


def all_finite(values: np.ndarray) -> bool:
    """Whether a float array holds no NaN/inf, in one numpy call: its float64 sum is finite exactly
    then (NaN and ±inf propagate, inf − inf is NaN; finite float32/float64 values of any realistic
    count cannot overflow a float64 sum... except float64 near 1.8e308, which the cast to float32
    has already turned into inf)."""
    return math.isfinite(values.sum(dtype=np.float64))


def check_finite_inputs(obs: Mapping[str, Any], kwargs: Mapping[str, Any]) -> None:
    """Raise `RequestError` naming the key if any float input is NaN/inf as `POLICY_DTYPE`.

    Runs after `normalize_observation` (which has cast state/environment state/prefix); integer
    inputs (images) are finite by construction.
    """
    for key, value in (*obs.items(), *kwargs.items()):
        if type(value) is np.ndarray and value.dtype.kind == "f":
            cast = value if value.dtype == POLICY_DTYPE else to_policy_dtype(value)
            if not all_finite(cast):
                bad = int(np.size(cast) - np.count_nonzero(np.isfinite(cast)))
                raise RequestError(f"{key}: {bad} value(s) NaN or inf as {POLICY_DTYPE} (the policy's dtype)")


def check_actions(chunk: Any) -> np.ndarray:
    """The policy's chunk as float32 `[H, A]`, or `PolicyOutputError`: nothing non-finite is ever sent."""
    actions = np.asarray(chunk, dtype=np.float32)
    if actions.ndim != 2:
        raise PolicyOutputError(f"policy returned actions of shape {list(actions.shape)}, expected [H, A]")
    if not all_finite(actions):
        bad = int(actions.size - np.count_nonzero(np.isfinite(actions)))
        raise PolicyOutputError(f"policy returned {bad} of {actions.size} action values NaN or inf; not sent")
    return actions


def _as_array(value: Any, key: str, *, kinds: str, ndim: int) -> np.ndarray:
    if type(value) is np.ndarray and value.dtype.kind in kinds and value.ndim == ndim:  # the usual case
        return value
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


_OPENPI_KEYS = {"state": STATE_KEY, "prompt": "task"}


def _float_vector(value: Any) -> np.ndarray:
    return to_policy_dtype(np.asarray(value) if isinstance(value, list) else value)


def _hwc_image(value: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(value.transpose(1, 2, 0))


def _checked_prefix(value: Any, action_dim: int | None) -> np.ndarray:
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # overflow to inf: refused with the key named
            return check_prefix(_as_array(value, "prefix", kinds="biuf", ndim=2), action_dim)
    except RequestError:
        raise
    except ValueError as exc:
        raise RequestError(str(exc)) from None


class ObservationPlan:
    """How `normalize_observation` turned one request into (observation, kwargs): for every output
    key, where in the request it came from and what was done to it.

    Every check that plan made depends only on the request's structure — keys, dtypes, shapes,
    strings and numbers — never on array contents, so it holds for any request of the same
    `codec.FrameLayout` (whose bytes outside the array payloads are identical): `apply` replays
    the plan on such a request without redoing the checks. Value checks (NaN/inf) stay per request.
    """

    __slots__ = ("steps",)

    def __init__(self, steps: list[tuple[bool, str, tuple[Any, ...] | None, Any]]) -> None:
        self.steps = steps
        """(into kwargs?, key, source path in the request or None for a constant, transform or constant)"""

    def apply(self, msg: Mapping[Any, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        obs: dict[str, Any] = {}
        kwargs: dict[str, Any] = {}
        for to_kwargs, key, path, fn in self.steps:
            if path is None:
                value = fn
            else:
                value = msg[path[0]] if len(path) == 1 else msg[path[0]][path[1]]
                if fn is not None:
                    value = fn(value)
            (kwargs if to_kwargs else obs)[key] = value
        return obs, kwargs


def normalize_observation(msg: Any, metadata: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """Turn a decoded request into (LeRobot observation, predict_chunk kwargs), validating it.

    Accepts LeRobot or openpi key names; checks `observation.state` against `state_dim`, each
    metadata camera as uint8 `[H, W, 3]` (CHW is transposed), and the RTC/indicator extensions.
    """
    return plan_observation(msg, metadata).apply(msg)


def plan_observation(msg: Any, metadata: Any) -> ObservationPlan:
    """Validate a decoded request's structure and return the plan that normalises it (see
    `ObservationPlan`); `RequestError` names the first problem."""
    if not isinstance(msg, Mapping):
        raise RequestError(f"request: expected a map (observation dict), got {type(msg).__name__}")
    obs: dict[str, Any] = {}
    source: dict[str, tuple[Any, ...]] = {}
    transform: dict[str, Any] = {}
    for key, value in msg.items():
        if type(key) is not str and not isinstance(key, str):
            raise RequestError(f"request: keys must be strings, got {key!r}")
        if key.startswith("observation"):
            dest = key
            if key.startswith("observation/"):  # openpi's flat LIBERO/DROID style
                dest = "observation." + key.split("/", 1)[1].replace("/", ".")
        elif key == "images":
            if not isinstance(value, Mapping):
                raise RequestError(f"images: expected a map camera -> array, got {type(value).__name__}")
            for cam, img in value.items():
                obs[camera_key(cam)] = img
                source[camera_key(cam)] = (key, cam)
            continue
        else:
            dest = _OPENPI_KEYS.get(key, key)
        obs[dest] = value
        source[dest] = (key,)
    kwargs: dict[str, Any] = {}
    state_dim = getattr(metadata, "state_dim", None)
    if STATE_KEY not in obs:
        if state_dim:
            raise RequestError(f"observation.state: missing (expected float32 [{state_dim}])")
    else:
        st = _as_array(obs[STATE_KEY], STATE_KEY, kinds="biuf", ndim=1)
        if state_dim and st.shape[0] != state_dim:
            raise RequestError(f"observation.state: expected shape [{state_dim}], got {list(st.shape)}")
        transform[STATE_KEY] = _float_vector  # NaN/inf (also after the cast): check_finite_inputs
    if ENV_KEY in obs:
        _as_array(obs[ENV_KEY], ENV_KEY, kinds="biuf", ndim=1)
        transform[ENV_KEY] = _float_vector
    for key in [k for k in obs if k.startswith(IMAGE_PREFIX)]:
        img = _as_array(obs[key], key, kinds="u", ndim=3)
        if img.dtype.itemsize != 1:  # kind "u" and one byte: uint8
            raise RequestError(f"{key}: expected uint8, got {img.dtype}")
        shape = img.shape
        if shape[-1] != 3 and shape[0] == 3:
            transform[key] = _hwc_image
            shape = (*shape[1:], shape[0])
        if shape[-1] != 3:
            raise RequestError(f"{key}: expected [H, W, 3] or [3, H, W], got {list(shape)}")
    for cam in getattr(metadata, "cameras", ()) or ():
        if camera_key(cam) not in obs:
            raise RequestError(f"observation.images.{cam}: missing (the policy uses camera {cam!r})")
    task = obs.get("task", "")
    if not isinstance(task, str):
        raise RequestError(f"task: expected a string, got {type(task).__name__}")
    obs["task"] = task
    try:  # the policy layer's own checks: what the server accepts, the policy accepts
        prefix = obs.pop("prefix", None)
        if prefix is not None:
            transform["prefix"] = functools.partial(_checked_prefix, action_dim=getattr(metadata, "action_dim", None))
            transform["prefix"](prefix)  # its shape is checked now (its values again per request)
            kwargs["prefix"] = prefix
        if "delay" in obs:
            kwargs["delay"] = check_delay(obs.pop("delay"))
        if "indicator" in obs:
            kwargs["indicator"] = check_indicator(obs.pop("indicator"))
    except RequestError:
        raise
    except ValueError as exc:
        raise RequestError(str(exc)) from None
    steps: list[tuple[bool, str, tuple[Any, ...] | None, Any]] = []
    for to_kwargs, values in ((False, obs), (True, kwargs)):
        for key, value in values.items():
            if key in transform:  # a source value and what is done to it
                steps.append((to_kwargs, key, source[key], transform.get(key)))
            elif isinstance(value, str | int | type(None)) and not isinstance(value, bool | np.ndarray):
                steps.append((to_kwargs, key, None, value))  # task, delay, indicator: immutable constants
            else:
                steps.append((to_kwargs, key, source[key], None))  # passed through as sent
    return ObservationPlan(steps)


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
        self.pending = 0
        """Jobs submitted and not yet settled; read and written on the event loop thread only, so 0
        there means the worker runs nothing (its last job returned before settling)."""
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
                loop.call_soon_threadsafe(self._settle, fut, result, error)

    def _settle(self, fut: asyncio.Future, result: Any, error: BaseException | None) -> None:
        self.pending -= 1
        _settle(fut, result, error)

    def submit(self, fn: Callable[[], Any]) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self.pending += 1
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


OVERSIZED_DROP_S = 1.0
"""How long a connection that announced an oversized frame is kept (not read) after its 1009 close
frame went out, so a well-behaved client can read the code before the connection is dropped."""


class _RequestCache:
    """Per connection: its previous frame's layout and the observation plan made for that layout.
    Used by one request at a time (the connection's handler awaits each), on the loop or the worker."""

    __slots__ = ("layout", "plan")

    def __init__(self) -> None:
        self.layout = FrameLayout()
        self.plan: ObservationPlan | None = None


class _GuardedConnection(ServerConnection):
    """A server connection that knows when its pending request began arriving (for the frame timeout),
    keeps the server's open-connection count (for the connection cap), and never reads the rest of
    an oversized frame."""

    open_count = 0  # replaced per server by a subclass attribute
    on_limit: Callable[[str, ServerConnection, str], None] | None = None  # the server's `_closed`

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        type(self).open_count += 1
        self.partial_since: float | None = None
        self.last_request = time.monotonic()
        self.oversized = False
        super().connection_made(transport)

    def connection_lost(self, exc: Exception | None) -> None:
        type(self).open_count -= 1
        super().connection_lost(exc)

    def _drop_oversized(self) -> None:
        """The frame header announced more than `max_size`: websockets has sent close 1009 and would
        now read and discard the rest (31 MiB of an attacker's bomb, over and over, costing this
        process the CPU the policy needs). Stop reading instead — the sender blocks once the socket
        buffers fill — and drop the connection shortly after."""
        self.oversized = True
        self.transport.pause_reading()
        asyncio.get_running_loop().call_later(OVERSIZED_DROP_S, self.transport.abort)
        if self.on_limit is not None:
            self.on_limit("message_size", self, "frame larger than the message size limit; closed (1009), not read")

    def data_received(self, data: bytes) -> None:
        if self.oversized:  # bytes already read before reading paused
            return
        super().data_received(data)
        if isinstance(getattr(self.protocol, "parser_exc", None), PayloadTooBig):
            self._drop_oversized()
            return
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
        self._inline_limits = self.config.inline_decode_limits()
        self._policy_ms: deque[float] = deque(maxlen=INLINE_POLICY_CALLS)
        """Durations of the latest policy calls: whether the policy is fast enough to run inline."""
        self._server: Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._worker: _Worker | None = None
        self._connection_type = type("_Connection", (_GuardedConnection,), {"open_count": 0, "on_limit": self._closed})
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
