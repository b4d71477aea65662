"""Argument types shared by every command: refuse absurd values at parse time, in one line.

argparse calls these as `type=`; an `argparse.ArgumentTypeError` becomes
`chi0 CMD: error: argument --flag: <message>` (exit 2) instead of a traceback later, or worse, a run
that "succeeds" with `--workers 0` or `--rate -50`. One module so every command refuses the same
things the same way.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any

from chi0.utils.backend import BACKENDS

__all__ = [
    "add_backend_args",
    "backend_args",
    "byte_size",
    "finite_float",
    "image_size",
    "int_at_least",
    "non_negative_float",
    "port",
    "positive_float",
    "positive_int",
    "seconds",
]


def _number(text: str, kind: type) -> float | int:
    try:
        return kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def finite_float(text: str) -> float:
    """A float that is not NaN or ±inf."""
    value = float(_number(text, float))
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite float > 0 (rates, learning rates, timeouts)."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """A finite float >= 0 (safety limits, waits)."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def int_at_least(low: int) -> Callable[[str], int]:
    """An integer >= `low` (argparse shows the function's name in some messages, so it is kept)."""

    def parse(text: str) -> int:
        value = int(_number(text, int))
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {text!r}")
        return value

    parse.__name__ = f"int>={low}"
    return parse


positive_int = int_at_least(1)
"""An integer >= 1 (episodes, steps, workers)."""


def port(text: str) -> int:
    """A TCP port 0..65535 (0: any free port)."""
    value = int(_number(text, int))
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 0..65535, got {text!r}")
    return value


def image_size(text: str) -> tuple[int, int]:
    """`HxW` with both sides >= 1, e.g. 96x128."""
    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 96x128, got {text!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"height and width must be >= 1, got {text!r}")
    return h, w


def byte_size(text: str) -> int:
    """'500MB', '2GB', '64KB', '123' (bytes) -> bytes, at least 1."""
    t = text.strip().upper()
    number, mult = t, 1
    for suffix, m in (("GB", 1 << 30), ("MB", 1 << 20), ("KB", 1 << 10), ("B", 1)):
        if t.endswith(suffix):
            number, mult = t[: -len(suffix)], m
            break
    value = finite_float(number) * mult
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 byte, got {text!r}")
    return int(value)


def add_backend_args(p: argparse.ArgumentParser, what: str) -> None:
    """`--backend local|ray` and `--address HOST:PORT` for a command whose `what` fan out as tasks.

    Every command that fans out independent jobs takes the same two flags, so a user who learned
    `chi0 demo --backend ray` can run `chi0 eval sim` or `chi0 sim collect` on the same cluster.
    """
    p.add_argument("--backend", default="local", choices=BACKENDS,
                   help=f"where {what} run: local process pool, or Ray (pip install 'chi0[ray]'); "
                        "results do not depend on it")
    p.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="Ray cluster to join (--backend ray); default: a local Ray instance")


def backend_args(args: argparse.Namespace) -> dict[str, Any]:
    """`backend=` and `address=` from the flags `add_backend_args` added."""
    return {"backend": args.backend, "address": args.address}


def seconds(text: str) -> float:
    """A duration > 0: plain seconds (`90`) or with a unit (`90s`, `20m`, `1.5h`)."""
    units = {"s": 1.0, "m": 60.0, "h": 3600.0}
    t = text.strip().lower()
    scale = units.get(t[-1:])
    value = positive_float(t[:-1] if scale is not None else t) if t else positive_float(text)
    return value * (scale or 1.0)
