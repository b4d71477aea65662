"""openpi's wire format: msgpack with numpy arrays as `{__ndarray__, data, dtype, shape}` maps.

Encoding is byte-compatible with `openpi_client.msgpack_numpy` (arrays and numpy scalars as
`__npgeneric__`). Decoding is stricter than openpi's, because a server must survive whatever
arrives: only numeric/bool dtypes, a shape that matches the byte count, bounded nesting — anything
else raises `DecodeError` naming the problem, never executes anything (msgpack has no pickle).
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

__all__ = ["DecodeError", "packb", "unpackb"]

_ALLOWED_KINDS = frozenset("biuf")  # bool, signed, unsigned, float — never object/void/complex


class DecodeError(ValueError):
    """The bytes are not a valid openpi-protocol message."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise TypeError(f"cannot encode numpy dtype {obj.dtype} (openpi's format has no object/void/complex)")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": arr.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} in an openpi message")


def packb(obj: Any) -> bytes:
    """Encode `obj` (dicts, lists, str, numbers, numpy arrays/scalars) as openpi does."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def _dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    if not isinstance(raw, str) or len(raw) > 8:
        raise DecodeError(f"ndarray dtype: expected a short numpy dtype string like '<f4', got {raw!r}")
    try:
        dt = np.dtype(raw)
    except TypeError as exc:
        raise DecodeError(f"ndarray dtype: {raw!r} is not a numpy dtype ({exc})") from None
    if dt.kind not in _ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise DecodeError(f"ndarray dtype: {raw!r} not allowed (only bool/int/uint/float)")
    return dt


def _hook(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        get = obj.get
        data = get(b"data", get("data"))
        shape = get(b"shape", get("shape"))
        dt = _dtype(get(b"dtype", get("dtype")))
        if not isinstance(data, bytes | bytearray):
            raise DecodeError(f"ndarray data: expected bytes, got {type(data).__name__}")
        if not isinstance(shape, list | tuple) or len(shape) > 8:
            raise DecodeError(f"ndarray shape: expected a list of at most 8 sizes, got {shape!r}")
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
            raise DecodeError(f"ndarray shape: sizes must be non-negative integers, got {shape!r}")
        n = 1
        for s in shape:
            n *= s
        if n * dt.itemsize != len(data):
            raise DecodeError(
                f"ndarray: shape {list(shape)} of dtype {dt.str} needs {n * dt.itemsize} bytes, got {len(data)}"
            )
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        dt = _dtype(obj.get(b"dtype", obj.get("dtype")))
        value = obj.get(b"data", obj.get("data"))
        if not isinstance(value, bool | int | float):
            raise DecodeError(f"npgeneric data: expected a number, got {type(value).__name__}")
        try:
            return dt.type(value)
        except (OverflowError, ValueError) as exc:
            raise DecodeError(f"npgeneric: {value!r} does not fit {dt.str} ({exc})") from None
    return obj


def unpackb(data: bytes, *, max_depth: int = 32) -> Any:
    """Decode one message; raise `DecodeError` for anything malformed."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"expected a binary frame, got {type(data).__name__}")
    try:
        obj = msgpack.unpackb(
            data, object_hook=_hook, raw=False, strict_map_key=False, use_list=True
        )
    except DecodeError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise DecodeError(f"malformed msgpack ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # msgpack raises a few odd types on garbage; all mean the same here
        raise DecodeError(f"malformed msgpack ({type(exc).__name__}: {exc})") from None
    _check_depth(obj, max_depth)
    return obj


def _check_depth(obj: Any, limit: int) -> None:
    stack = [(obj, 0)]
    while stack:
        cur, depth = stack.pop()
        if depth > limit:
            raise DecodeError(f"message nests deeper than {limit} levels")
        if isinstance(cur, dict):
            stack.extend((v, depth + 1) for v in cur.values())
        elif isinstance(cur, list):
            stack.extend((v, depth + 1) for v in cur)
