"""Read and write safetensors files piece by piece, so a merge never holds a whole checkpoint.

`safetensors.safe_open` validates each input header. Tensor data is then read with positioned
reads (`os.preadv`) of element ranges into buffers the caller reuses: the page cache serves
them at copy speed, nothing is mapped into the process (so RSS stays at the buffers, with no
page-fault cost per 4 KiB), and any number of threads can read one file at once.

`PositionalWriter` writes the safetensors header first (every shape and dtype is known before
a single value is mixed) and then lets any thread write any piece of any tensor at its final
offset (`os.pwrite`), so output tensors are produced in parallel, in pieces, in any order; it
checks on close that every byte arrived.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import struct
import threading
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import safe_open

# safetensors dtype names -> torch dtypes (the ones torch can hold).
DTYPES: dict[str, torch.dtype] = {
    "BOOL": torch.bool,
    "U8": torch.uint8,
    "I8": torch.int8,
    "I16": torch.int16,
    "I32": torch.int32,
    "I64": torch.int64,
    "F16": torch.float16,
    "BF16": torch.bfloat16,
    "F32": torch.float32,
    "F64": torch.float64,
}
for _name, _attr in (("U16", "uint16"), ("U32", "uint32"), ("U64", "uint64"),
                     ("F8_E4M3", "float8_e4m3fn"), ("F8_E5M2", "float8_e5m2")):
    if hasattr(torch, _attr):
        DTYPES[_name] = getattr(torch, _attr)
DTYPE_NAMES = {v: k for k, v in DTYPES.items()}
DTYPE_SIZES = {k: torch.empty((), dtype=v).element_size() for k, v in DTYPES.items()}
FLOAT_DTYPES = frozenset({"F16", "BF16", "F32", "F64", "F8_E4M3", "F8_E5M2"})


def is_float(dtype: str) -> bool:
    """Whether tensors of this safetensors dtype are mixed (integers and bools are copied)."""
    return dtype in FLOAT_DTYPES


@dataclass(frozen=True)
class TensorInfo:
    """Where one tensor lives in a safetensors file."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    begin: int  # absolute byte offset in the file
    end: int

    @property
    def nbytes(self) -> int:
        return self.end - self.begin

    @property
    def itemsize(self) -> int:
        return DTYPE_SIZES[self.dtype]

    @property
    def numel(self) -> int:
        n = 1
        for d in self.shape:
            n *= d
        return n


class SafetensorsFile:
    """One safetensors file opened for positioned reads of whole tensors or element ranges."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            # Let the safetensors library validate the header (offsets, dtypes, sizes).
            with safe_open(str(self.path), framework="pt") as fh:
                keys = list(fh.keys())
                self.metadata: dict[str, str] | None = fh.metadata()
        except FileNotFoundError:
            raise FileNotFoundError(f"{self.path}: file not found") from None
        except Exception as exc:
            raise ValueError(f"{self.path}: not a valid safetensors file ({exc})") from None
        with open(self.path, "rb") as fh:
            (header_len,) = struct.unpack("<Q", fh.read(8))
            header = json.loads(fh.read(header_len))
        data_start = 8 + header_len
        self.tensors: dict[str, TensorInfo] = {}
        for name in keys:
            entry = header[name]
            if entry["dtype"] not in DTYPES:
                raise ValueError(f"{self.path}: tensor {name!r} has dtype {entry['dtype']} that torch cannot hold")
            b, e = entry["data_offsets"]
            self.tensors[name] = TensorInfo(name, entry["dtype"], tuple(entry["shape"]), data_start + b,
                                            data_start + e)
        self._fd: int | None = None
        self._fd_lock = threading.Lock()
        self._mm: mmap.mmap | None = None

    def fileno(self) -> int:
        """The file opened for positioned reads (opened on first use, shared by every thread)."""
        with self._fd_lock:
            if self._fd is None:
                self._fd = os.open(self.path, os.O_RDONLY)
            return self._fd

    def close(self) -> None:
        """Close the file. A memory map still viewed by `mapped()` tensors stays valid: the views
        keep it alive (the file descriptor is not needed once mapped)."""
        self._mm = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __del__(self) -> None:  # file descriptors are a finite resource in long merges
        with contextlib.suppress(Exception):
            self.close()

    def read_bytes(self, name: str, start: int = 0, stop: int | None = None) -> torch.Tensor:
        """Bytes `[start, stop)` of tensor `name`'s data as a fresh uint8 tensor."""
        info = self.tensors[name]
        stop = info.nbytes if stop is None else stop
        buf = torch.empty(stop - start, dtype=torch.uint8)
        self._pread(name, info.begin + start, buf)
        return buf

    def read_into(self, name: str, start: int, stop: int, out: torch.Tensor) -> torch.Tensor:
        """Elements `[start, stop)` of tensor `name` into the front of `out` (a reused contiguous
        buffer of any dtype, large enough); returns them as a flat view in the tensor's dtype."""
        info = self.tensors[name]
        size = info.itemsize
        raw = out.reshape(-1).view(torch.uint8)[: (stop - start) * size]
        self._pread(name, info.begin + start * size, raw)
        return raw.view(DTYPES[info.dtype])

    def _pread(self, name: str, offset: int, buf: torch.Tensor) -> None:
        """Fill the uint8 tensor `buf` from absolute file `offset` (positioned: safe from any thread)."""
        if buf.numel():
            pread_exact(self.fileno(), memoryview(buf.numpy()), offset, f"{self.path}: tensor {name!r}")

    def read_flat(self, name: str, start: int = 0, stop: int | None = None) -> torch.Tensor:
        """Elements `[start, stop)` of tensor `name` in its own dtype, flattened (a fresh tensor)."""
        info = self.tensors[name]
        size = info.itemsize
        stop = info.numel if stop is None else stop
        return self.read_bytes(name, start * size, stop * size).view(DTYPES[info.dtype])

    def read(self, name: str) -> torch.Tensor:
        """The whole tensor `name` with its shape."""
        return self.read_flat(name).reshape(self.tensors[name].shape)

    def mapped(self) -> dict[str, torch.Tensor]:
        """Every tensor as a read-only view of a memory map of the file.

        Why: the α search evaluates many mixes of all candidates; mapped, their weights live in
        the page cache (clean, file-backed pages the kernel can drop and re-read) instead of
        anonymous memory, so candidates larger than RAM slow the search down rather than kill it.
        Never write to these tensors.
        """
        if self._mm is None:
            self._mm = mmap.mmap(self.fileno(), 0, access=mmap.ACCESS_READ)
        out = {}
        with warnings.catch_warnings():  # torch warns that the buffer is not writable: we never write
            warnings.simplefilter("ignore", UserWarning)
            for name, info in self.tensors.items():
                if info.numel == 0:
                    out[name] = torch.empty(info.shape, dtype=DTYPES[info.dtype])
                    continue
                flat = torch.frombuffer(self._mm, dtype=DTYPES[info.dtype], count=info.numel, offset=info.begin)
                out[name] = flat.reshape(info.shape)
        return out


def pread_exact(fd: int, view: memoryview, offset: int, what: str) -> None:
    """Fill `view` from `fd` at `offset` (a short read means the file is truncated)."""
    got = os.preadv(fd, [view], offset)
    while got < len(view):
        n = os.preadv(fd, [view[got:]], offset + got)
        if n <= 0:
            raise ValueError(f"{what}: truncated data")
        got += n


def element_ranges(numel: int, chunk_elements: int) -> Iterator[tuple[int, int]]:
    """Split `numel` elements into consecutive ranges of `chunk_elements` each (the last shorter)."""
    step = max(1, int(chunk_elements))
    if numel == 0:
        yield 0, 0
        return
    for start in range(0, numel, step):
        yield start, min(numel, start + step)


@dataclass(frozen=True)
class TensorSpec:
    """What the writer must know about one output tensor before any data is written."""

    name: str
    dtype: str
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        n = DTYPE_SIZES[self.dtype]
        for d in self.shape:
            n *= d
        return n


def data_order(specs: Sequence[TensorSpec]) -> list[TensorSpec]:
    """Order data by element size, largest first (stable), so every tensor starts aligned."""
    return sorted(specs, key=lambda s: -DTYPE_SIZES[s.dtype])


class PositionalWriter:
    """Write a safetensors file whose tensors arrive in pieces, from any thread, in any order.

    The header is written at once and the file sized to its final length; `write_at(name,
    start, chunk)` puts elements `[start, start + len(chunk))` of tensor `name` in place.
    `close()` checks that every byte arrived, then makes the file durable (fsync).
    """

    def __init__(self, path: str | os.PathLike[str], specs: Sequence[TensorSpec],
                 metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.specs = list(specs)
        header: dict[str, object] = {}
        if metadata:
            header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
        offset = 0
        self._offsets: dict[str, int] = {}
        for spec in self.specs:
            header[spec.name] = {"dtype": spec.dtype, "shape": list(spec.shape),
                                 "data_offsets": [offset, offset + spec.nbytes]}
            self._offsets[spec.name] = offset
            offset += spec.nbytes
        raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
        raw += b" " * (-len(raw) % 8)  # 8-byte aligned data, as the reference writer does
        self._data_start = 8 + len(raw)
        self._by_name = {spec.name: spec for spec in self.specs}
        self._written = dict.fromkeys(self._by_name, 0)
        self._lock = threading.Lock()
        self.unflushed = 0  # bytes written since the last `flush` (the merge starts write-back early)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.pwrite(self._fd, struct.pack("<Q", len(raw)) + raw, 0)
        os.ftruncate(self._fd, self._data_start + offset)

    def write_at(self, name: str, start: int, chunk: torch.Tensor) -> None:
        """Elements `[start, start + chunk.numel())` of tensor `name` (flat, in the tensor's dtype)."""
        spec = self._by_name.get(name)
        if spec is None:
            raise ValueError(f"{self.path}: tensor {name!r} is not in the header")
        if DTYPE_NAMES.get(chunk.dtype) != spec.dtype:
            raise ValueError(f"{self.path}: tensor {name!r} is {spec.dtype}, got a {chunk.dtype} chunk")
        if chunk.numel() == 0:
            return
        data = memoryview(chunk.contiguous().reshape(-1).view(torch.uint8).numpy())
        begin = start * DTYPE_SIZES[spec.dtype]
        if start < 0 or begin + len(data) > spec.nbytes:
            raise ValueError(f"{self.path}: tensor {name!r} got bytes [{begin}, {begin + len(data)}) "
                             f"beyond its {spec.nbytes} bytes")
        pos = self._data_start + self._offsets[name] + begin
        done = 0
        while done < len(data):
            done += os.pwrite(self._fd, data[done:], pos + done)
        with self._lock:
            self._written[name] += len(data)
            self.unflushed += len(data)

    def flush(self) -> None:
        """Write what has arrived to disk now (fdatasync), so that `close` has less left to wait for."""
        with self._lock:
            self.unflushed = 0
            fd = self._fd
        if fd is not None:
            with contextlib.suppress(OSError):  # closed meanwhile by an abort
                getattr(os, "fdatasync", os.fsync)(fd)  # macOS has no fdatasync

    def close(self) -> None:
        """Check completeness and fsync. Overlapping pieces count twice, so 'complete' means
        exactly `nbytes` per tensor written once each, as the merge does."""
        try:
            missing = [s for s in self.specs if self._written[s.name] != s.nbytes]
            if missing:
                s = missing[0]
                raise ValueError(f"{self.path}: tensor {s.name!r} got {self._written[s.name]} of its "
                                 f"{s.nbytes} bytes ({len(missing)} tensors incomplete)")
            os.fsync(self._fd)
        finally:
            self.abort()

    def abort(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.abort()
