"""Read and write safetensors files piece by piece, so a merge never holds a whole checkpoint.

`safetensors.safe_open` validates each input header. Tensor data is then read through a
memory map of the file, as zero-copy views of element ranges (the float64 accumulation reads
straight from the page cache, no intermediate copy). A touched page of a memory map stays
resident, and counts in the process RSS, until the map is closed, so streaming gigabytes
through one map would grow RSS to the size of the inputs: `release()` tells the kernel
(`madvise(MADV_DONTNEED)`) that a consumed range is no longer needed, which keeps RSS at the
size of the chunks in flight. Whole tensors can also be read with `os.pread` into a buffer.

`StreamingWriter` writes the safetensors header first (every shape and dtype is known before
a single value is mixed) and then appends each tensor's bytes in order, so an output tensor
can be produced and written in pieces.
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
        self._mm: mmap.mmap | None = None
        self._map_tensor: torch.Tensor | None = None
        self._lock = threading.Lock()
        self._fd_lock = threading.Lock()

    def _map(self) -> torch.Tensor:
        """The whole file as a read-only uint8 tensor backed by a memory map (created once)."""
        with self._lock:
            if self._map_tensor is None:
                self._mm = mmap.mmap(self._fileno(), 0, access=mmap.ACCESS_READ)
                with warnings.catch_warnings():  # read-only buffer: we never write through these views
                    warnings.simplefilter("ignore", UserWarning)
                    self._map_tensor = torch.frombuffer(self._mm, dtype=torch.uint8)
            return self._map_tensor

    def view_flat(self, name: str, start: int = 0, stop: int | None = None) -> torch.Tensor:
        """Elements `[start, stop)` of tensor `name` as a zero-copy view of the memory map.

        Read-only: never write to it. Call `release` once the range has been consumed."""
        info = self.tensors[name]
        size = info.itemsize
        stop = info.numel if stop is None else stop
        b = info.begin + start * size
        return self._map()[b: info.begin + stop * size].view(DTYPES[info.dtype])

    def release(self, name: str, start: int = 0, stop: int | None = None) -> None:
        """Drop the pages of elements `[start, stop)` of `name` from this process (not from the
        page cache): they no longer count in RSS; touching them again simply re-reads them."""
        if self._mm is None:
            return
        info = self.tensors[name]
        size = info.itemsize
        stop = info.numel if stop is None else stop
        page = mmap.PAGESIZE
        b = (info.begin + start * size) // page * page
        e = -(-(info.begin + stop * size) // page) * page
        e = min(e, len(self._mm))
        if e > b:
            self._mm.madvise(mmap.MADV_DONTNEED, b, e - b)

    def _fileno(self) -> int:
        with self._fd_lock:
            if self._fd is None:
                self._fd = os.open(self.path, os.O_RDONLY)
            return self._fd

    def close(self) -> None:
        self._map_tensor = None
        if self._mm is not None:
            with contextlib.suppress(BufferError):  # a view still alive elsewhere: let GC unmap it
                self._mm.close()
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
        if stop > start:
            view = memoryview(buf.numpy())
            got = 0
            while got < len(view):
                n = os.preadv(self._fileno(), [view[got:]], info.begin + start + got)
                if n <= 0:
                    raise ValueError(f"{self.path}: truncated data for tensor {name!r}")
                got += n
        return buf

    def read_flat(self, name: str, start: int = 0, stop: int | None = None) -> torch.Tensor:
        """Elements `[start, stop)` of tensor `name` in its own dtype, flattened."""
        info = self.tensors[name]
        size = info.itemsize
        stop = info.numel if stop is None else stop
        return self.read_bytes(name, start * size, stop * size).view(DTYPES[info.dtype])

    def read(self, name: str) -> torch.Tensor:
        """The whole tensor `name` with its shape."""
        return self.read_flat(name).reshape(self.tensors[name].shape)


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


class StreamingWriter:
    """Write a safetensors file whose tensors arrive in pieces, in `specs` order.

    The header is written at once; `write(chunk)` appends bytes of the current tensor and
    moves to the next one when it is full. `close()` checks every byte arrived.
    """

    def __init__(self, path: str | os.PathLike[str], specs: Sequence[TensorSpec],
                 metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.specs = list(specs)
        header: dict[str, object] = {}
        if metadata:
            header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
        offset = 0
        for spec in self.specs:
            header[spec.name] = {"dtype": spec.dtype, "shape": list(spec.shape),
                                 "data_offsets": [offset, offset + spec.nbytes]}
            offset += spec.nbytes
        raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
        raw += b" " * (-len(raw) % 8)  # 8-byte aligned data, as the reference writer does
        self._fh = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._fh.write(struct.pack("<Q", len(raw)))
        self._fh.write(raw)
        self._index = 0
        self._written = 0  # bytes of the current tensor
        self._skip_empty()

    def _skip_empty(self) -> None:
        while self._index < len(self.specs) and self.specs[self._index].nbytes == 0:
            self._index += 1

    @property
    def current(self) -> TensorSpec | None:
        return self.specs[self._index] if self._index < len(self.specs) else None

    def write(self, chunk: torch.Tensor) -> None:
        if chunk.numel() == 0:  # empty tensors have no bytes (and were skipped in the header order)
            return
        spec = self.current
        if spec is None:
            raise ValueError(f"{self.path}: more data written than the header declares")
        if DTYPE_NAMES.get(chunk.dtype) != spec.dtype:
            raise ValueError(f"{self.path}: tensor {spec.name!r} is {spec.dtype}, got a {chunk.dtype} chunk")
        data = chunk.contiguous().reshape(-1).view(torch.uint8).numpy()
        if self._written + data.nbytes > spec.nbytes:
            raise ValueError(f"{self.path}: tensor {spec.name!r} got more than its {spec.nbytes} bytes")
        self._fh.write(memoryview(data))
        self._written += data.nbytes
        if self._written == spec.nbytes:
            self._index += 1
            self._written = 0
            self._skip_empty()

    def close(self) -> None:
        missing = self.current
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        if missing is not None:
            raise ValueError(f"{self.path}: tensor {missing.name!r} and later ones were not fully written")

    def abort(self) -> None:
        self._fh.close()
