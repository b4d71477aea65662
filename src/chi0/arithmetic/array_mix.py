"""Σ αᵢθᵢ on numpy arrays in float64, cast back to the leaf's dtype — fast enough not to dominate a merge.

One function serves the streamed chunks of an orbax merge, the in-memory mixes of the α search and the naive
baseline, so all three agree bit for bit.

Why the casts are hand-made: the arithmetic itself (a multiply and an add per candidate) is cheap, but
ml_dtypes' float64 → bfloat16 cast runs element by element at ~100 M elements/s (9.7 ms per million on the
2-core development machine, the whole of the rest of a 4-candidate mix costing ~4 ms). `cast_to_bfloat16`
gives the same bits in ~1.2 ms: numpy's vectorised float64 → float32 cast (round to nearest even), then a
rounding of the float32 bits to their top 16. Rounding twice equals rounding once except where the float32
lands exactly on a bfloat16 tie (its low 16 bits are 0x8000; the first rounding may have made it) and for
NaN; those few elements are cast by ml_dtypes itself. A bfloat16 input is widened by shifting its bits into
a float32 (exact). A whole 4-candidate bf16 mix went from 11.8 to 8.5 ms per million outputs (CPU time,
loaded machine).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Executor

import numpy as np

BLOCK_ELEMENTS = 1 << 17  # per-thread float64 work buffers of 1 MB each, reused: they stay in cache
_TIE = 0x8000  # low 16 bits of a float32 exactly halfway between two bfloat16 values
_LOCAL = threading.local()


def bfloat16_dtype() -> np.dtype | None:
    """ml_dtypes' bfloat16 (shipped with jax), or None where it is not installed."""
    try:
        import ml_dtypes  # comes with jax (the optional extra chi0[jax]); numpy has no bfloat16
    except ImportError:
        return None
    return np.dtype(ml_dtypes.bfloat16)


_BF16 = bfloat16_dtype()


def is_mixed(dtype: np.dtype) -> bool:
    """Floating leaves are mixed; integer and bool leaves must be identical and are copied."""
    return np.issubdtype(dtype, np.floating) or dtype.kind == "V" or "float" in dtype.name


class _Buffers:
    """One thread's scratch: float64 accumulator and term, a float32 and a uint32 block, a bool block."""

    def __init__(self, n: int) -> None:
        self.acc, self.tmp = np.empty(n, np.float64), np.empty(n, np.float64)
        self.f32, self.u32, self.flag = np.empty(n, np.float32), np.empty(n, np.uint32), np.empty(n, np.bool_)


def _buffers() -> _Buffers:
    bufs = getattr(_LOCAL, "bufs", None)
    if bufs is None:
        bufs = _LOCAL.bufs = _Buffers(BLOCK_ELEMENTS)
    return bufs


def cast_to_bfloat16(src: np.ndarray, out: np.ndarray, bufs: _Buffers) -> None:
    """`out[...] = src` for 1-D float64 `src` and bfloat16 `out`, bit for bit as ml_dtypes casts (round to
    nearest even), through `bufs`' scratch blocks (each at least `src`'s size)."""
    n = src.size
    f, w, flag = bufs.f32[:n], bufs.u32[:n], bufs.flag[:n]
    u = f.view(np.uint32)
    with np.errstate(over="ignore", invalid="ignore"):  # overflow to ±inf and NaN are what the cast must give
        np.copyto(f, src, casting="unsafe")  # round to nearest even, vectorised
        nan = not np.isfinite(np.add.reduce(f))  # cheap guard: only a non-finite sum needs the NaN scan
    # above the tie (low 16 bits > 0x8000) the carry rounds the magnitude up, into the exponent where it must
    # (FLT_MAX → inf); below it the bits are truncated; at the tie itself the float32 step may have made it
    np.add(u, _TIE - 1, out=w)
    np.right_shift(w, 16, out=w)
    np.copyto(out.view(np.uint16), w, casting="unsafe")
    np.bitwise_and(u, 0xFFFF, out=w)
    np.equal(w, _TIE, out=flag)
    tie = bool(flag.any())
    if nan:  # NaN (and the uint32 sum's wrap-around, which only NaN bits reach): ml_dtypes decides
        flag |= np.isnan(f)
    if tie or nan:
        idx = np.flatnonzero(flag)
        with np.errstate(over="ignore", invalid="ignore"):
            out[idx] = src[idx].astype(out.dtype)


def _to_float64(src: np.ndarray, dst: np.ndarray, bufs: _Buffers) -> None:
    """`dst[...] = src` (exact): a bfloat16 is the top half of a float32, so its bits are shifted in — the
    ml_dtypes cast is element by element and took a quarter of a mix."""
    if src.dtype == _BF16:
        f = bufs.f32[: src.size]
        np.left_shift(src.view(np.uint16), 16, out=f.view(np.uint32), dtype=np.uint32)
        with np.errstate(invalid="ignore"):  # a signalling NaN becomes a quiet one, as in ml_dtypes' own cast
            np.copyto(dst, f)
    else:
        np.copyto(dst, src, casting="unsafe")


def _mix_range(used: Sequence[tuple[np.ndarray, np.float64]], out: np.ndarray, start: int, stop: int) -> None:
    """`out[start:stop]` of the mix, block by block in this thread's buffers."""
    bufs = _buffers()
    bf16 = out.dtype == _BF16
    for lo in range(start, stop, BLOCK_ELEMENTS):
        hi = min(stop, lo + BLOCK_ELEMENTS)
        acc, tmp = bufs.acc[: hi - lo], bufs.tmp[: hi - lo]
        _to_float64(used[0][0][lo:hi], acc, bufs)
        acc *= used[0][1]
        for flat, a in used[1:]:
            _to_float64(flat[lo:hi], tmp, bufs)
            tmp *= a
            acc += tmp
        if bf16:
            cast_to_bfloat16(acc, out[lo:hi], bufs)
        else:
            np.copyto(out[lo:hi], acc, casting="unsafe")


def mix_arrays(parts: Sequence[np.ndarray], alpha: Sequence[float], dtype: np.dtype, *,
               pool: Executor | None = None, pieces: int = 1) -> np.ndarray:
    """Σ αᵢ partsᵢ in float64, cast back to `dtype` (round to nearest even; bf16 stays bf16).

    Terms are added in order, each converted, scaled and added as separate IEEE operations, block by block in
    reused buffers — the same value as `sum(a * p.astype(float64) for ...).astype(dtype)`, without a float64
    copy of the whole array. Only non-zero weights take part, so a one-hot α reproduces that candidate exactly.
    With a `pool`, the array is cut into `pieces` ranges mixed in parallel (numpy releases the GIL); every
    element is computed the same way, so the result does not depend on the cut."""
    used = [(np.asarray(p).reshape(-1), np.float64(a)) for p, a in zip(parts, alpha) if a != 0.0]
    shape = np.shape(parts[0])
    size = used[0][0].size
    out = np.empty(size, dtype=np.dtype(dtype))
    blocks = -(-size // BLOCK_ELEMENTS)
    pieces = max(1, min(pieces, blocks)) if pool is not None else 1
    if pieces == 1:
        _mix_range(used, out, 0, size)
    else:
        step = -(-blocks // pieces) * BLOCK_ELEMENTS
        futures = [pool.submit(_mix_range, used, out, lo, min(size, lo + step)) for lo in range(0, size, step)]
        for f in futures:
            f.result()
    return out.reshape(shape)


def mix_or_copy(parts: Sequence[np.ndarray], alpha: Sequence[float], dtype: np.dtype, where: Callable[[], str],
                *, pool: Executor | None = None, pieces: int = 1) -> np.ndarray:
    """`mix_arrays` for floating leaves; integer/bool leaves must be equal in every candidate and are copied
    (else one line naming `where()`)."""
    if is_mixed(dtype):
        return mix_arrays(parts, alpha, dtype, pool=pool, pieces=pieces)
    for p in parts[1:]:
        if not np.array_equal(parts[0], p):
            raise ValueError(f"{where()}: {dtype} array differs between candidates; integer/bool arrays must be "
                             "identical across candidates")
    return np.asarray(parts[0])
