"""openpi's wire format: msgpack with numpy arrays as `{__ndarray__, data, dtype, shape}` maps.

Encoding is byte-compatible with `openpi_client.msgpack_numpy` (arrays and numpy scalars as
`__npgeneric__`). Decoding is stricter than openpi's, because a server must survive whatever
arrives: only numeric/bool dtypes, a shape that matches the byte count — anything else raises
`DecodeError` naming the problem, never executes anything (msgpack has no pickle).

Why a decoder of our own instead of `msgpack.unpackb`: a server must bound the work and memory a
frame can cost *before* materialising it. A 31 MiB frame holding a list of 32 M small ints (or
empty maps) decodes to gigabytes of Python objects in tens of seconds inside `msgpack.unpackb`,
and no after-the-fact check can take that back. This decoder counts elements, nesting depth and
materialised bytes as it goes (`DecodeLimits`) and stops at the first limit crossed, so the cost of
any frame is O(limits), not O(frame). It is also zero-copy for arrays: the `data` of an
`__ndarray__` becomes a read-only numpy view into the received frame rather than a copy — which is
what keeps the server's round trip close to a bare echo of the same bytes. Observations have a few
dozen elements, so a pure-Python walk costs microseconds.
"""

from __future__ import annotations

import functools
import struct
import threading
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

__all__ = ["DecodeError", "DecodeLimitError", "DecodeLimits", "FrameLayout", "packb", "unpackb"]

_ALLOWED_KINDS = frozenset("biuf")  # bool, signed, unsigned, float — never object/void/complex
_ELEMENT_BYTES = 64  # rough CPython cost of one decoded element (an int, a dict slot, a list slot)


class DecodeError(ValueError):
    """The bytes are not a valid openpi-protocol message (or exceed a decoding limit)."""


class DecodeLimitError(DecodeError):
    """The message crossed a `DecodeLimits` cap (elements, depth, decoded bytes): it may be valid,
    only too costly under these limits — a server decoding under a tight budget can retry it under
    its full limits elsewhere."""


@dataclass(frozen=True)
class DecodeLimits:
    """Caps applied *while* decoding one message; crossing one raises `DecodeError` at once.

    The defaults are generous for observations (a few dozen elements, a handful of arrays) and tiny
    for what an attacker needs to hurt a server: at most `max_elements` Python objects are ever
    created per frame and at most `max_decoded_bytes` are copied out of it (array data is not
    copied at all).
    """

    max_depth: int = 32
    """Deepest nesting of maps/lists."""
    max_elements: int = 10_000
    """Total decoded items (every map key and value, list item, scalar and string) in one message."""
    max_decoded_bytes: int = 16 * 1024 * 1024
    """Bytes materialised beyond the frame itself: strings copied out plus ~64 B per element."""


DEFAULT_LIMITS = DecodeLimits()


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise TypeError(f"cannot encode numpy dtype {obj.dtype} (openpi's format has no object/void/complex)")
    if isinstance(obj, np.ndarray):
        # the array's own buffer when contiguous (no copy); shape from `obj` (ascontiguousarray makes 0-d 1-d)
        data = obj.data if obj.flags.c_contiguous else obj.tobytes()
        return {b"__ndarray__": True, b"data": data, b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} in an openpi message")


_PACKERS = threading.local()


def packb(obj: Any) -> bytes:
    """Encode `obj` (dicts, lists, str, numbers, numpy arrays/scalars) as openpi does.

    One reused `msgpack.Packer` per thread: `msgpack.packb` builds a packer (and its buffer) per call."""
    packer = getattr(_PACKERS, "packer", None)
    if packer is None:
        packer = _PACKERS.packer = msgpack.Packer(default=_encode, use_bin_type=True)
    try:
        return packer.pack(obj)
    except BaseException:
        _PACKERS.packer = None  # a failed pack may leave partial bytes in the buffer
        raise


@functools.lru_cache(maxsize=64)
def _dtype_of(raw: str) -> np.dtype:
    return _dtype(raw)


def _dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes | memoryview):
        raw = bytes(raw).decode("ascii", "replace")
    if not isinstance(raw, str) or len(raw) > 8:
        raise DecodeError(f"ndarray dtype: expected a short numpy dtype string like '<f4', got {raw!r}")
    try:
        dt = np.dtype(raw)
    except TypeError as exc:
        raise DecodeError(f"ndarray dtype: {raw!r} is not a numpy dtype ({exc})") from None
    if dt.kind not in _ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise DecodeError(f"ndarray dtype: {raw!r} not allowed (only bool/int/uint/float)")
    return dt


def _get(obj: dict[Any, Any], key: str) -> Any:
    """openpi writes the array-map keys as bytes; accept str keys too."""
    value = obj.get(_BYTES_KEYS[key])
    return obj.get(key) if value is None else value


_BYTES_KEYS = {k: k.encode() for k in ("data", "shape", "dtype")}


def _ndarray(obj: dict[Any, Any]) -> np.ndarray:
    data, shape, raw_dtype = _get(obj, "data"), _get(obj, "shape"), _get(obj, "dtype")
    dt = _dtype_of(raw_dtype) if type(raw_dtype) is str else _dtype(raw_dtype)
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"ndarray data: expected bytes, got {type(data).__name__}")
    if not isinstance(shape, list | tuple) or len(shape) > 8:
        raise DecodeError(f"ndarray shape: expected a list of at most 8 sizes, got {shape!r}")
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise DecodeError(f"ndarray shape: sizes must be non-negative integers, got {shape!r}")
    n = 1
    for s in shape:
        n *= s
    if n * dt.itemsize != len(data):
        raise DecodeError(f"ndarray: shape {list(shape)} of dtype {dt.str} needs {n * dt.itemsize} bytes, "
                          f"got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape)  # a read-only view, no copy


def _npgeneric(obj: dict[Any, Any]) -> Any:
    dt = _dtype(_get(obj, "dtype"))
    value = _get(obj, "data")
    if not isinstance(value, bool | int | float):
        raise DecodeError(f"npgeneric data: expected a number, got {type(value).__name__}")
    try:
        return dt.type(value)
    except (OverflowError, ValueError) as exc:
        raise DecodeError(f"npgeneric: {value!r} does not fit {dt.str} ({exc})") from None


_NDARRAY_KEYS = (b"__ndarray__", "__ndarray__")
_NPGENERIC_KEYS = (b"__npgeneric__", "__npgeneric__")
_HASHABLE_KEYS = (str, bytes, int, float, bool, type(None))

_ND_HEAD_DATA = b"\xc4\x0b__ndarray__\xc3\xc4\x04data"
_ND_DTYPE = b"\xc4\x05dtype"
_ND_SHAPE = b"\xc4\x05shape"

_U8, _U16, _U32, _U64 = struct.Struct(">B"), struct.Struct(">H"), struct.Struct(">I"), struct.Struct(">Q")
_I8, _I16, _I32, _I64 = struct.Struct(">b"), struct.Struct(">h"), struct.Struct(">i"), struct.Struct(">q")
_F32, _F64 = struct.Struct(">f"), struct.Struct(">d")
_FIXED = {0xCA: _F32, 0xCB: _F64, 0xCC: _U8, 0xCD: _U16, 0xCE: _U32, 0xCF: _U64,
          0xD0: _I8, 0xD1: _I16, 0xD2: _I32, 0xD3: _I64}
_SIZE_UINT = {0xCC: _U8, 0xCD: _U16, 0xCE: _U32}
_BIN_LEN = {0xC4: _U8, 0xC5: _U16, 0xC6: _U32}
_DTYPES = {raw.encode(): np.dtype(raw) for raw in ("|u1", "<f4", "<f8", "|b1", "<i8", "<i4", "<u2", "<i2", "<f2")}
"""The dtype strings observations use, as they appear in the frame (anything else: `_dtype_of`)."""
_LEN = {0xC4: _U8, 0xC5: _U16, 0xC6: _U32, 0xD9: _U8, 0xDA: _U16, 0xDB: _U32,
        0xDC: _U16, 0xDD: _U32, 0xDE: _U16, 0xDF: _U32}


class _Decoder:
    """One message's walk: position, element and byte budgets; `value()` decodes one object."""

    __slots__ = ("arrays", "budget_bytes", "budget_elements", "buf", "end", "limits", "pos", "raw")

    def __init__(self, data: bytes | bytearray | memoryview, limits: DecodeLimits) -> None:
        # Walk an immutable `bytes` (indexing, `startswith` and `struct` are fastest on it, and array
        # views into it are read-only); bin values and array data are views through `buf`.
        self.raw = data if type(data) is bytes else bytes(data)
        self.buf = memoryview(self.raw)
        self.pos = 0
        self.end = len(self.raw)
        self.limits = limits
        self.budget_elements = limits.max_elements
        self.budget_bytes = limits.max_decoded_bytes
        self.arrays: list[tuple[np.ndarray, int]] = []
        """Every array the fast path built, with the offset of its data (for `FrameLayout`)."""

    def _take(self, n: int) -> int:
        start = self.pos
        if n > self.end - start:
            raise DecodeError(f"malformed msgpack: truncated message: needs {n} more bytes at offset {start}, "
                              f"only {self.end - start} left")
        self.pos = start + n
        return start

    def _count(self, n: int, nbytes: int = 0) -> None:
        self.budget_elements -= n
        self.budget_bytes -= n * _ELEMENT_BYTES + nbytes
        if self.budget_elements < 0:
            raise DecodeLimitError(f"message has more than {self.limits.max_elements} elements")
        if self.budget_bytes < 0:
            raise DecodeLimitError(f"message would decode to more than {self.limits.max_decoded_bytes} bytes")

    def value(self, depth: int) -> Any:
        buf, pos = self.raw, self.pos
        if pos >= self.end:
            raise DecodeError(f"malformed msgpack: truncated message: ends at offset {pos} where a value should start")
        b = buf[pos]
        self.pos = pos + 1
        if b <= 0x7F:
            return b
        if b >= 0xE0:
            return b - 0x100
        if b >= 0xA0:
            if b <= 0xBF:
                return self._str(b & 0x1F)
        elif b >= 0x90:
            return self._list(b & 0x0F, depth)
        else:
            if b == 0x84:
                arr = self._openpi_ndarray(depth)
                if arr is not None:
                    return arr
            return self._map(b & 0x0F, depth)
        if b == 0xC0:
            return None
        if b == 0xC2:
            return False
        if b == 0xC3:
            return True
        fixed = _FIXED.get(b)
        if fixed is not None:
            return fixed.unpack_from(buf, self._take(fixed.size))[0]
        size = _LEN.get(b)
        if size is None:  # 0xC1 (never used) and the ext family: openpi messages have no extensions
            raise DecodeError(f"malformed msgpack: unsupported type byte 0x{b:02x} at offset {pos}")
        n = size.unpack_from(buf, self._take(size.size))[0]
        if b <= 0xC6:
            start = self._take(n)
            return self.buf[start: start + n]  # bin: a view into the frame (zero-copy)
        if b <= 0xDB:
            return self._str(n)
        if b <= 0xDD:
            return self._list(n, depth)
        return self._map(n, depth)

    def _openpi_ndarray(self, depth: int) -> np.ndarray | None:
        """Fast path for the exact bytes openpi's packer writes for an array (None: not that layout).

        `{b"__ndarray__": True, b"data": <bin>, b"dtype": <fixstr>, b"shape": [<fixint>...]}` is read
        with a few `startswith` checks on the frame instead of eleven generic values; anything else
        takes the general path. The array is built directly over the frame's bytes (no copy).
        """
        raw, pos, end = self.raw, self.pos, self.end
        if depth >= self.limits.max_depth or not raw.startswith(_ND_HEAD_DATA, pos):
            return None
        p = pos + 20
        if p + 5 > end:
            return None
        tag = raw[p]
        size = _BIN_LEN.get(tag)
        if size is None:
            return None
        n = size.unpack_from(raw, p + 1)[0]
        data_start = p + 1 + size.size
        p = data_start + n
        if p + 8 > end or not raw.startswith(_ND_DTYPE, p):
            return None
        slen = raw[p + 7] - 0xA0
        if not 0 <= slen <= 8:
            return None
        dt_raw = raw[p + 8: p + 8 + slen]
        p += 8 + slen
        if p + 8 > end or not raw.startswith(_ND_SHAPE, p):
            return None
        ndim = raw[p + 7] - 0x90
        if not 0 <= ndim <= 8:
            return None
        p += 8
        shape = []
        for _ in range(ndim):  # sizes as openpi writes them: fixint, uint8, uint16 or uint32
            if p >= end:
                return None
            tag = raw[p]
            if tag <= 0x7F:
                shape.append(tag)
                p += 1
                continue
            size = _SIZE_UINT.get(tag)
            if size is None or p + 1 + size.size > end:
                return None
            shape.append(size.unpack_from(raw, p + 1)[0])
            p += 1 + size.size
        self._count(9 + ndim)
        self.pos = p
        dt = _DTYPES.get(dt_raw) or _dtype_of(str(dt_raw, "ascii", "replace"))
        count = 1
        for s in shape:
            count *= s
        if count * dt.itemsize != n:
            raise DecodeError(f"ndarray: shape {shape} of dtype {dt.str} needs {count * dt.itemsize} bytes, got {n}")
        arr = np.ndarray(shape, dt, raw, data_start)  # over immutable bytes: a read-only view, no copy
        self.arrays.append((arr, data_start))
        return arr

    def _str(self, n: int) -> str:
        if n > 64:  # short strings (keys, prompts) are covered by the per-element allowance
            self._count(0, n)
        raw, start = self.raw, self.pos
        if n > self.end - start:
            self._take(n)  # raises: truncated
        self.pos = start + n
        try:
            return raw[start: self.pos].decode()
        except UnicodeDecodeError as exc:
            raise DecodeError(f"malformed msgpack: string at offset {start} is not UTF-8 ({exc.reason})") from None

    def _list(self, n: int, depth: int) -> list[Any]:
        if depth >= self.limits.max_depth:
            raise DecodeLimitError(f"message nests deeper than {self.limits.max_depth} levels")
        if n > self.end - self.pos:  # every item needs at least one byte
            raise DecodeError(f"malformed msgpack: truncated message: a list of {n} items at offset {self.pos} cannot fit")
        self._count(n)
        value = self.value
        out = [value(depth + 1) for _ in range(n)]
        for i, item in enumerate(out):
            if type(item) is memoryview:
                self._count(0, len(item))  # a bin value outside an array is copied out of the frame
                out[i] = bytes(item)
        return out

    def _map(self, n: int, depth: int) -> Any:
        if depth >= self.limits.max_depth:
            raise DecodeLimitError(f"message nests deeper than {self.limits.max_depth} levels")
        if 2 * n > self.end - self.pos:
            raise DecodeError(f"malformed msgpack: truncated message: a map of {n} entries at offset {self.pos} cannot fit")
        self._count(2 * n)
        value = self.value
        out: dict[Any, Any] = {}
        for _ in range(n):
            key = value(depth + 1)
            if type(key) is memoryview:
                key = bytes(key)
            elif not isinstance(key, _HASHABLE_KEYS):
                raise DecodeError(f"map key: expected a string or number, got {type(key).__name__}")
            out[key] = value(depth + 1)
        if _NDARRAY_KEYS[0] in out or _NDARRAY_KEYS[1] in out:
            return _ndarray(out)
        if _NPGENERIC_KEYS[0] in out or _NPGENERIC_KEYS[1] in out:
            return _npgeneric(out)
        for key, item in out.items():
            if type(item) is memoryview:
                self._count(0, len(item))
                out[key] = bytes(item)
        return out


class _Slot:
    """Where array number `index` goes in a `FrameLayout` skeleton."""

    __slots__ = ("index",)

    def __init__(self, index: int) -> None:
        self.index = index


class _NotALayout(Exception):
    pass


def _skeleton(value: Any, slots: dict[int, int]) -> Any:
    kind = type(value)
    if kind is dict:
        return {k: _skeleton(v, slots) for k, v in value.items()}
    if kind is list:
        return [_skeleton(v, slots) for v in value]
    if kind is np.ndarray:
        if id(value) not in slots:  # an array the fast path did not build (its offset is unknown)
            raise _NotALayout
        return _Slot(slots[id(value)])
    return value  # str, bytes, numbers, None, numpy scalars: immutable, shared between frames


def _rebuild(skeleton: Any, arrays: list[np.ndarray]) -> Any:
    kind = type(skeleton)
    if kind is dict:
        return {k: _rebuild(v, arrays) for k, v in skeleton.items()}
    if kind is list:
        return [_rebuild(v, arrays) for v in skeleton]
    if kind is _Slot:
        return arrays[skeleton.index]
    return skeleton


class FrameLayout:
    """The layout of one connection's previous frame, so the next frame like it decodes in microseconds.

    A client sends the same observation structure every time; only the array payloads change. A
    frame of the previous one's length whose bytes outside those payloads are all the same has,
    byte for byte, the same msgpack structure (payload bytes are opaque to the parser: their lengths
    sit in the headers) — so the same decoded value, element count and depth, with new array views.
    `unpackb(..., layout=)` then compares a few hundred header bytes and builds the views instead of
    walking the message; any other frame is decoded in full and becomes the new layout.
    """

    MAX_HEADER_BYTES = 64 * 1024
    """Frames with more bytes outside array payloads than this are not kept as a layout."""

    __slots__ = ("_arrays", "_flat", "_flat_slots", "_gaps", "_length", "_limits", "_skeleton", "hits")

    def __init__(self) -> None:
        self._length = -1
        self._limits: DecodeLimits | None = None
        self._gaps: list[tuple[int, bytes]] = []
        self._arrays: list[tuple[int, tuple[int, ...], np.dtype]] = []
        self._skeleton: Any = None
        self._flat: dict[Any, Any] | None = None
        self._flat_slots: list[tuple[Any, int]] = []
        self.hits = 0
        """Frames decoded from the layout (for tests and benchmarks)."""

    def decode(self, raw: bytes, limits: DecodeLimits) -> tuple[bool, Any]:
        """(True, value) when `raw` matches the layout (decoded under the same limits), else (False, None)."""
        if len(raw) != self._length or (limits is not self._limits and limits != self._limits):
            return False, None
        for start, gap in self._gaps:
            if not raw.startswith(gap, start):
                return False, None
        self.hits += 1
        arrays = [np.ndarray(shape, dt, raw, off) for off, shape, dt in self._arrays]
        if self._flat is not None:  # a map of scalars and arrays (the usual observation): no recursion
            out = self._flat.copy()
            for key, index in self._flat_slots:
                out[key] = arrays[index]
            return True, out
        return True, _rebuild(self._skeleton, arrays)

    def learn(self, raw: bytes, value: Any, arrays: list[tuple[np.ndarray, int]], limits: DecodeLimits) -> None:
        self._length = -1  # no layout unless this one is complete
        regions = sorted(arrays, key=lambda item: item[1])  # (array, data offset) in frame order
        gaps, prev = [], 0
        for arr, off in regions:
            gaps.append((prev, raw[prev:off]))
            prev = off + arr.nbytes
        gaps.append((prev, raw[prev:]))
        if sum(len(g) for _, g in gaps) > self.MAX_HEADER_BYTES:
            return
        try:
            skeleton = _skeleton(value, {id(arr): i for i, (arr, _) in enumerate(regions)})
        except _NotALayout:
            return
        self._gaps, self._skeleton, self._limits = gaps, skeleton, limits
        self._arrays = [(off, arr.shape, arr.dtype) for arr, off in regions]
        self._flat, self._flat_slots = None, []
        if type(skeleton) is dict and not any(type(v) in (dict, list) for v in skeleton.values()):
            # array keys hold None in `_flat` (so a copy keeps a full decode's key order) until filled in
            self._flat = {k: (None if type(v) is _Slot else v) for k, v in skeleton.items()}
            self._flat_slots = [(k, v.index) for k, v in skeleton.items() if type(v) is _Slot]
        self._length = len(raw)


def unpackb(data: bytes | bytearray | memoryview, *, limits: DecodeLimits | None = None,
            max_depth: int | None = None, layout: FrameLayout | None = None) -> Any:
    """Decode one message within `limits`; raise `DecodeError` for anything malformed or too costly.

    Arrays come back as read-only numpy views into `data` (which they keep alive; a `bytearray` or
    `memoryview` is copied to `bytes` once first). Crossing a limit raises `DecodeLimitError`.
    With `layout` (one per connection), a frame laid out like the previous one skips the walk.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"expected a binary frame, got {type(data).__name__}")
    limits = limits or DEFAULT_LIMITS
    if max_depth is not None:
        limits = DecodeLimits(max_depth=max_depth, max_elements=limits.max_elements,
                              max_decoded_bytes=limits.max_decoded_bytes)
    if layout is not None and type(data) is bytes:
        hit, out = layout.decode(data, limits)
        if hit:
            return out
    dec = _Decoder(data, limits)
    if dec.end == 0:
        raise DecodeError("malformed msgpack: empty frame")
    try:
        out = dec.value(0)
    except RecursionError:
        raise DecodeLimitError("message nests too deeply") from None
    if dec.pos != dec.end:
        raise DecodeError(f"malformed msgpack: extra bytes after the message: {dec.end - dec.pos} at offset {dec.pos}")
    out = bytes(out) if type(out) is memoryview else out
    if layout is not None:
        layout.learn(dec.raw, out, dec.arrays, limits)
    return out
