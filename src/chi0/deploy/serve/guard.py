"""The policy server's guards: the one worker thread, the connection guard and the watchdog.

`PolicyServer` (`server.py`) answers requests; what keeps hostile or careless clients from costing
it more than one request lives here. `Worker` runs request work (decode, validate, infer, encode)
off the event loop, one job at a time (the policy is not assumed thread-safe).
`GuardedConnection` counts open connections (the cap), notes when a pending request began arriving
(the frame timeout) and never reads the rest of an oversized frame. `watchdog` closes a
connection that idles or leaves a request half-sent past the configured timeouts.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import PayloadTooBig

__all__ = ["OVERSIZED_DROP_S", "GuardedConnection", "Worker", "watchdog"]


class Worker:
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


class GuardedConnection(ServerConnection):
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


async def watchdog(ws: GuardedConnection, busy: list[bool], *, idle_s: float | None, frame_s: float | None,
                   closed: Callable[[str, ServerConnection, str], None]) -> None:
    """Close `ws` when it idles (`idle_s`) or leaves a request half-sent (`frame_s`) past its timeout
    while not `busy[0]` (a request being answered); `closed(reason, ws, detail)` counts and logs it."""
    limits = [t for t in (idle_s, frame_s) if t]
    if not limits:
        return
    poll = min(max(min(limits) / 4, 0.02), 1.0)
    while True:
        await asyncio.sleep(poll)
        if busy[0]:
            continue
        now = time.monotonic()
        if frame_s and ws.partial_since is not None and now - ws.partial_since > frame_s:
            closed("frame", ws, f"request incomplete after {frame_s:g}s; closing")
            # no closing handshake: the peer is mid-frame and could not answer one; drop the bytes now
            ws.transport.abort()
            return
        if idle_s and now - ws.last_request > idle_s:
            closed("idle", ws, f"no request for {idle_s:g}s; closing")
            await ws.close(code=1001, reason=f"idle for {idle_s:g}s")
            return
