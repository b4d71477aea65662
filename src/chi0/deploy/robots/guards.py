"""Process-wide guards a robot driver holds while its motors are enabled.

A real arm must be stopped by its driver's stop sequence on every way a run can end, and must not
be interrupted halfway through that sequence:

* `StopGuard.install()` makes SIGTERM behave like SIGINT (a `Terminated`, which is a
  `KeyboardInterrupt`, unwinds the main thread through the driver's `close()`), where SIGTERM
  still has Python's default (process killed, arm left enabled), and chains `threading.excepthook`
  so an uncaught exception in any thread calls `on_thread_error` (the driver records a fault and
  the control loop stops the run).
* `signals_deferred()` holds SIGINT/SIGTERM during the stop sequence: a second Ctrl-C while the arm
  parks is noted and logged, not a `KeyboardInterrupt` that skips the disable.

Signal handlers can only be changed from the main thread; elsewhere these are no-ops.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

from chi0.utils import get_logger

__all__ = ["StopGuard", "Terminated", "signals_deferred"]

log = get_logger(__name__)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like SIGINT's KeyboardInterrupt (the same stop follows)."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated(f"signal {signal.Signals(signum).name}")


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


class StopGuard:
    """SIGTERM → `Terminated` and uncaught thread exceptions → `on_thread_error`, until `remove()`."""

    def __init__(self, on_thread_error: Callable[[str], None]) -> None:
        self.on_thread_error = on_thread_error
        self._old_term: Any = None
        self._old_hook: Any = None
        self.installed = False

    def install(self) -> None:
        if self.installed:
            return
        self.installed = True
        if _in_main_thread() and signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
            self._old_term = signal.signal(signal.SIGTERM, _raise_terminated)
        if _in_main_thread() and signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
            # a run started in the background by a non-interactive shell inherits SIGINT ignored:
            # `kill -INT` would then leave the arm enabled
            signal.signal(signal.SIGINT, signal.default_int_handler)
        self._old_hook = threading.excepthook
        threading.excepthook = self._hook

    def _hook(self, args: Any) -> None:
        name = getattr(args.thread, "name", "?")
        try:
            if self.installed:  # a guard removed while a later one still chains to it only passes on
                self.on_thread_error(f"uncaught {args.exc_type.__name__} in thread {name!r}: {args.exc_value}")
        finally:
            (self._old_hook or threading.__excepthook__)(args)

    def remove(self) -> None:
        if not self.installed:
            return
        self.installed = False
        if self._old_term is not None and _in_main_thread():
            signal.signal(signal.SIGTERM, self._old_term)
        self._old_term = None
        if threading.excepthook == self._hook:
            threading.excepthook = self._old_hook or threading.__excepthook__


@contextlib.contextmanager
def signals_deferred(what: str) -> Iterator[list[int]]:
    """While the block runs, SIGINT/SIGTERM are logged and collected (yielded list), not raised."""
    got: list[int] = []
    if not _in_main_thread():
        yield got
        return

    def note(signum: int, frame: Any) -> None:
        got.append(signum)
        log.warning("%s received during %s: finishing it first (the arm must not be left raised)",
                    signal.Signals(signum).name, what)

    old = {s: signal.signal(s, note) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield got
    finally:
        for s, h in old.items():
            signal.signal(s, h)
