"""Streaming weight merging: θ = Σ αᵢ θᵢ, tensor by tensor, piece by piece.

Why streaming: real candidates are billions of parameters. Each output tensor is produced
from element ranges of the same tensor in every candidate (`chunk_elements` each, read with
positioned reads into reused per-thread buffers) and written at its final offset in an output
safetensors file whose header was written first, so peak memory is a few piece buffers per
thread — never a whole candidate. Pieces are independent, so the work is spread over threads
(the reads, writes and tensor kernels all release the GIL).

Accumulation is float64 by default (as the reference averages in float64; `accumulate=
"float32"` halves the arithmetic's memory traffic) and the result is cast back to each
tensor's own dtype. Integer and bool tensors (step counters, index buffers) are not averaged:
they must be identical across candidates and are copied. Normalisation statistics files (small)
are mixed in memory with the same α whatever the weight method, as the statistics of the
α-mixture of the candidates' data (`chi0.arithmetic.stats_mix`), and so are openpi's
`assets/<asset_id>/norm_stats.json`.

Methods: `linear` (θ = Σ αᵢθᵢ), and, relative to a base checkpoint, `task_arithmetic`
(θ = θ_b + λ Σ αᵢ(θᵢ − θ_b)) and `ties` (trim each task vector to its top-`density` magnitudes,
elect a sign per element, average the agreeing values with weights α, θ = θ_b + λ·τ).
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import threading
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from chi0.arithmetic.checkpoint import Checkpoint, open_checkpoint
from chi0.arithmetic.orbax_io import looks_like_openpi_step, merge_orbax_checkpoints
from chi0.arithmetic.result import DEFAULT_ACCUMULATE, MergeResult, normalize_weights
from chi0.arithmetic.safetensors_io import (
    DTYPE_SIZES,
    DTYPES,
    PositionalWriter,
    SafetensorsFile,
    TensorSpec,
    data_order,
    element_ranges,
    is_float,
    pread_exact,
)
from chi0.arithmetic.stats_mix import mix_assets, mix_flat_stats, mix_stats_file
from chi0.policy.folder import MERGE_RESULT_FILE, MODEL_FILE, MODEL_INDEX_FILE
from chi0.utils import atomic_dir, get_logger, progress, write_json, write_result

log = get_logger(__name__)

METHODS = ("linear", "task_arithmetic", "ties")
ACCUMULATE_DTYPES = {"float64": torch.float64, "float32": torch.float32}
# Elements per piece (1 MiB of float32 per candidate): large enough that the Python and GIL cost
# per piece is small next to the copying and arithmetic, which then run in parallel across
# threads; small enough for a piece of every candidate to stay in the CPU caches (measured best
# among 32k–1M on a 2-core machine: benchmarks/bench_merge.py).
DEFAULT_CHUNK_ELEMENTS = 262144
SLAB_PIECES = 8  # pieces per unit of thread work: enough units to balance threads, few enough to be cheap
FLUSH_BYTES = 64 << 20  # start write-back of an output file every this many bytes


def accumulate_dtype(name: str) -> torch.dtype:
    if name not in ACCUMULATE_DTYPES:
        raise ValueError(f"accumulate: expected one of {tuple(ACCUMULATE_DTYPES)}, got {name!r}")
    return ACCUMULATE_DTYPES[name]


# ---------------------------------------------------------------------------------------------
# The arithmetic on one piece of one tensor (shared by the streaming and the naive merge, so
# the two agree bit for bit).


class Mixer:
    """Σ αᵢ partsᵢ of one piece in the accumulation dtype, into reused buffers.

    Every term is converted, scaled and added as separate, exactly rounded IEEE operations (no
    fused multiply-add, which vectorised and scalar code paths use differently), so an element's
    result does not depend on how the tensor is cut into pieces or how many threads run: the
    streaming and the naive merge agree bit for bit. Callers pass only non-zero weights, so a
    one-hot α reproduces a candidate exactly (1·θ), even beside a candidate holding inf/NaN.
    The returned tensor is a buffer reused by the next call: write it out first.
    """

    def __init__(self, accumulate: torch.dtype = torch.float64) -> None:
        self.acc_dtype = accumulate
        self._bufs: dict[object, torch.Tensor] = {}

    def _buf(self, key: object, n: int, dtype: torch.dtype) -> torch.Tensor:
        buf = self._bufs.get(key)
        if buf is None or buf.numel() < n:
            buf = self._bufs[key] = torch.empty(n, dtype=dtype)
        return buf[:n]

    def _cast(self, acc: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
        if out_dtype == acc.dtype:
            return acc
        out = self._buf(("out", out_dtype), acc.numel(), out_dtype)
        out.copy_(acc)
        return out

    def _accumulate(self, parts: Sequence[torch.Tensor], alpha: Sequence[float]) -> torch.Tensor:
        n = parts[0].numel()
        acc = self._buf("acc", n, self.acc_dtype)
        self._scaled(parts[0], alpha[0], acc)
        if len(parts) > 1:
            tmp = self._buf("tmp", n, self.acc_dtype)
            for part, a in zip(parts[1:], alpha[1:]):
                acc.add_(self._scaled(part, a, tmp))
        return acc

    def _scaled(self, part: torch.Tensor, a: float, out: torch.Tensor) -> torch.Tensor:
        """out = a·part in the accumulation dtype (converted first: a product in a narrower input
        dtype would be rounded there)."""
        if part.dtype == out.dtype:
            return torch.mul(part, float(a), out=out)
        out.copy_(part)
        return out.mul_(float(a))

    def linear(self, parts: Sequence[torch.Tensor], alpha: Sequence[float], out_dtype: torch.dtype
               ) -> torch.Tensor:
        """Σ αᵢ partsᵢ (flat), cast to `out_dtype`."""
        return self._cast(self._accumulate(parts, alpha), out_dtype)

    def task_arithmetic(self, base: torch.Tensor, parts: Sequence[torch.Tensor], alpha: Sequence[float],
                        scale: float, out_dtype: torch.dtype) -> torch.Tensor:
        """θ_b + λ(Σ αᵢθᵢ − θ_b): with α summing to 1 this is θ_b + λ Σ αᵢ(θᵢ − θ_b)."""
        acc = self._accumulate(parts, alpha)
        b = self._buf("base", acc.numel(), self.acc_dtype)
        b.copy_(base)
        acc.sub_(b).mul_(float(scale)).add_(b)
        return self._cast(acc, out_dtype)


def mix_tensors(parts: Sequence[torch.Tensor], alpha: Sequence[float], out_dtype: torch.dtype,
                accumulate: torch.dtype = torch.float64) -> torch.Tensor:
    """Σ αᵢ partsᵢ of whole tensors (a fresh tensor of `parts[0]`'s shape), with the streaming
    merge's arithmetic, so an in-memory mix equals the merged file."""
    used = [(p.reshape(-1), float(a)) for p, a in zip(parts, alpha) if a != 0.0]
    out = Mixer(accumulate).linear([p for p, _ in used], [a for _, a in used], out_dtype)
    return out.reshape(parts[0].shape)


def ties_mix(base: torch.Tensor, parts: Sequence[torch.Tensor], alpha: Sequence[float], scale: float,
             density: float, out_dtype: torch.dtype) -> torch.Tensor:
    """TIES-merging of one whole tensor (Yadav et al. 2023): trim, elect sign, disjoint weighted mean."""
    b = base.to(torch.float64).reshape(-1)
    taus = []
    for part in parts:
        tau = part.to(torch.float64).reshape(-1) - b
        k = math.ceil(density * tau.numel())
        if k < tau.numel():
            mag = tau.abs()
            if k <= 0:
                tau = torch.zeros_like(tau)
            else:
                threshold = torch.kthvalue(mag, tau.numel() - k + 1).values
                tau = torch.where(mag >= threshold, tau, torch.zeros_like(tau))
        taus.append(tau)
    a = torch.tensor([float(x) for x in alpha], dtype=torch.float64)
    stacked = torch.stack(taus)  # [n, numel]
    elected = torch.sign((a[:, None] * stacked).sum(0))
    agree = (torch.sign(stacked) == elected[None]) & (stacked != 0)
    w = a[:, None] * agree
    denom = w.sum(0)
    tau = torch.where(denom > 0, (w * stacked).sum(0) / denom.clamp_min(1e-300), torch.zeros_like(b))
    return (b + float(scale) * tau).reshape(base.shape).to(out_dtype)


# ---------------------------------------------------------------------------------------------
# Checking that candidates can be merged at all.


def _check_same_tensors(ckpts: Sequence[Checkpoint], maps: Sequence[dict[str, str]], what: str) -> None:
    """Same key set, dtypes and shapes everywhere; else name the first offending tensor and both files."""
    ref, ref_map = ckpts[0], maps[0]
    for ck, m in zip(ckpts[1:], maps[1:]):
        missing = [k for k in ref_map if k not in m]
        extra = [k for k in m if k not in ref_map]
        if missing:
            k = missing[0]
            raise ValueError(f"{what}: tensor {k!r} is in {ref.root / ref_map[k]} but not in {ck.path} "
                             f"({len(missing)} missing)")
        if extra:
            k = extra[0]
            raise ValueError(f"{what}: tensor {k!r} is in {ck.root / m[k]} but not in {ref.path} "
                             f"({len(extra)} extra)")
        for k in ref_map:
            a = ref.file(ref_map[k]).tensors[k]
            b = ck.file(m[k]).tensors[k]
            if a.shape != b.shape:
                raise ValueError(f"{what}: tensor {k!r} has shape {list(a.shape)} in {ref.root / ref_map[k]} "
                                 f"but {list(b.shape)} in {ck.root / m[k]}")
            if a.dtype != b.dtype:
                raise ValueError(f"{what}: tensor {k!r} has dtype {a.dtype} in {ref.root / ref_map[k]} "
                                 f"but {b.dtype} in {ck.root / m[k]}")


def _stats_maps(ckpts: Sequence[Checkpoint]) -> list[dict[str, dict[str, str]]]:
    """Per statistics file: per candidate, tensor -> file (a one-file map)."""
    ref = ckpts[0]
    for ck in ckpts[1:]:
        if ck.stats_files != ref.stats_files:
            raise ValueError(f"statistics files differ: {ref.path} has {ref.stats_files}, "
                             f"{ck.path} has {ck.stats_files}")
    out = []
    for name in ref.stats_files:
        maps = [{k: name for k in ck.file(name).tensors} for ck in ckpts]
        _check_same_tensors(ckpts, maps, f"statistics {name}")
        out.append(maps)
    return out


def open_candidates(candidates: Sequence[str | os.PathLike[str] | Checkpoint]) -> list[Checkpoint]:
    """Open every candidate and check they are the same format."""
    if len(candidates) < 1:
        raise ValueError("candidates: need at least one checkpoint")
    ckpts = [c if isinstance(c, Checkpoint) else open_checkpoint(c) for c in candidates]
    formats = {ck.format for ck in ckpts}
    if len(formats) > 1:
        detail = ", ".join(f"{ck.path} is {ck.format}" for ck in ckpts)
        raise ValueError(f"candidates are of different formats: {detail}")
    return ckpts


# ---------------------------------------------------------------------------------------------
# The streaming merge.


def _output_layout(ref: Checkpoint, ref_map: dict[str, str], max_shard_bytes: int | None,
                   single_name: str = MODEL_FILE) -> dict[str, list[str]]:
    """Output weight file -> keys. Default: the first candidate's sharding; else re-shard by size."""
    if max_shard_bytes is None:
        layout: dict[str, list[str]] = {}
        for k, fname in ref_map.items():
            out_name = single_name if ref.single_file else fname
            layout.setdefault(out_name, []).append(k)
        return layout
    shards: list[list[str]] = [[]]
    size = 0
    for k, fname in ref_map.items():
        nb = ref.file(fname).tensors[k].nbytes
        if shards[-1] and size + nb > max_shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append(k)
        size += nb
    if len(shards) == 1:
        return {MODEL_FILE: shards[0]}
    n = len(shards)
    return {f"model-{i + 1:05d}-of-{n:05d}.safetensors": keys for i, keys in enumerate(shards)}


@dataclass(frozen=True)
class _Job:
    """One unit of thread work: elements `[start, stop)` of one output tensor."""

    writer: PositionalWriter
    key: str
    dtype: str
    sources: tuple[SafetensorsFile, ...]
    base: SafetensorsFile | None
    method: str
    start: int
    stop: int


class _Merger:
    """Holds the opened candidates, plans output files as jobs and runs jobs from any thread."""

    def __init__(self, ckpts: Sequence[Checkpoint], alpha: np.ndarray, method: str, base: Checkpoint | None,
                 scale: float, density: float, chunk_elements: int, accumulate: torch.dtype) -> None:
        self.ckpts, self.alpha, self.method = list(ckpts), [float(a) for a in alpha], method
        self.base, self.scale, self.density = base, scale, density
        self.chunk = max(1, int(chunk_elements))
        self.accumulate = accumulate
        self.mixed = self.copied = 0
        self._local = threading.local()  # per worker thread: a Mixer and read buffers

    def _thread_state(self) -> _ThreadState:
        state = getattr(self._local, "state", None)
        if state is None:
            state = self._local.state = _ThreadState(Mixer(self.accumulate), len(self.ckpts) + 1, self.chunk)
        return state

    def plan_file(self, path: Path, keys: Sequence[str], maps: Sequence[dict[str, str]],
                  base_map: dict[str, str] | None, method: str) -> tuple[PositionalWriter, list[_Job]]:
        """Create the output file (header written, size set) and the jobs that fill it."""
        first = self.ckpts[0]
        infos = {k: first.file(maps[0][k]).tensors[k] for k in keys}
        specs = data_order([TensorSpec(k, infos[k].dtype, infos[k].shape) for k in keys])
        metadata = first.file(maps[0][keys[0]]).metadata if keys else None
        writer = PositionalWriter(path, specs, metadata)
        jobs = []
        for spec in writer.specs:
            sources = tuple(ck.file(m[spec.name]) for ck, m in zip(self.ckpts, maps))
            base = self.base.file(base_map[spec.name]) if (base_map is not None and method != "linear") else None
            numel = infos[spec.name].numel
            if not is_float(spec.dtype):
                self.copied += 1
            else:
                self.mixed += 1
            if numel == 0:
                continue
            slab = numel if (method == "ties" and is_float(spec.dtype)) else self.chunk * SLAB_PIECES
            for start, stop in element_ranges(numel, slab):
                jobs.append(_Job(writer, spec.name, spec.dtype, sources, base, method, start, stop))
        return writer, jobs

    def prefetch(self, job: _Job) -> None:
        """Start asynchronous reads of the job's input ranges into the page cache (a hint only)."""
        if not hasattr(os, "posix_fadvise"):
            return
        size = DTYPE_SIZES[job.dtype]
        files = [s for s, a in zip(job.sources, self.alpha) if a != 0.0 or not is_float(job.dtype)]
        if job.base is not None:
            files.append(job.base)
        for f in files:
            begin = f.tensors[job.key].begin + job.start * size
            with contextlib.suppress(OSError):
                os.posix_fadvise(f.fileno(), begin, (job.stop - job.start) * size, os.POSIX_FADV_WILLNEED)

    def run(self, job: _Job) -> int:
        """Produce and write the job's elements; return the output bytes it wrote."""
        if not is_float(job.dtype):
            return self._copy_identical(job)
        dtype = DTYPES[job.dtype]
        if job.method == "ties":
            key = job.key
            out = ties_mix(job.base.read(key), [s.read(key) for s in job.sources], self.alpha, self.scale,
                           self.density, dtype)
            job.writer.write_at(key, 0, out.reshape(-1))
            return out.numel() * out.element_size()
        state = self._thread_state()
        slots = [i for i, a in enumerate(self.alpha) if a != 0.0]
        alpha = [self.alpha[i] for i in slots]
        files = [job.sources[i] for i in slots]
        if job.method == "task_arithmetic":
            slots.append(len(self.ckpts))
            files.append(job.base)
        # The hot loop: positioned reads straight into this thread's buffers, mix, positioned write.
        fds = [f.fileno() for f in files]
        begins = [f.tensors[job.key].begin for f in files]
        views = [state.raw[i] for i in slots]
        typed = [state.typed(i, dtype) for i in slots]
        size = DTYPE_SIZES[job.dtype]
        for start in range(job.start, job.stop, self.chunk):
            n = min(self.chunk, job.stop - start)
            nbytes, offset = n * size, start * size
            for fd, begin, view in zip(fds, begins, views):
                pread_exact(fd, view[:nbytes], begin + offset, job.key)
            parts = [t[:n] for t in typed]
            if job.method == "task_arithmetic":
                out = state.mixer.task_arithmetic(parts[-1], parts[:-1], alpha, self.scale, dtype)
            else:
                out = state.mixer.linear(parts, alpha, dtype)
            job.writer.write_at(job.key, start, out)
        return (job.stop - job.start) * size

    def _copy_identical(self, job: _Job) -> int:
        """Integer/bool tensors: check every candidate (and the base) holds the same values; copy them."""
        state, key = self._thread_state(), job.key
        others = [*job.sources[1:], *([job.base] if job.base is not None else [])]
        for start in range(job.start, job.stop, self.chunk):
            stop = min(job.stop, start + self.chunk)
            first = job.sources[0].read_into(key, start, stop, state.buffers[0])
            for src in others:
                if not torch.equal(first, src.read_into(key, start, stop, state.buffers[1])):
                    raise ValueError(f"{job.dtype} tensor {key!r} differs between {job.sources[0].path} "
                                     f"and {src.path}; integer/bool tensors must be identical across candidates")
            job.writer.write_at(key, start, first)
        return (job.stop - job.start) * DTYPE_SIZES[job.dtype]


class _ThreadState:
    """One worker thread's Mixer and read buffers (one per candidate slot, plus the base)."""

    def __init__(self, mixer: Mixer, slots: int, chunk: int) -> None:
        self.mixer = mixer
        # 8 bytes fit any dtype's element
        self.buffers = [torch.empty(chunk * 8, dtype=torch.uint8) for _ in range(slots)]
        self.raw = [memoryview(b.numpy()) for b in self.buffers]
        self._typed: dict[tuple[int, torch.dtype], torch.Tensor] = {}

    def typed(self, slot: int, dtype: torch.dtype) -> torch.Tensor:
        view = self._typed.get((slot, dtype))
        if view is None:
            view = self._typed[(slot, dtype)] = self.buffers[slot].view(dtype)
        return view


class _Scheduler:
    """Runs jobs on worker threads and makes each output file durable as soon as it is complete.

    Write-back overlaps the arithmetic: a file is fsynced (on a flusher thread) once its last job
    is done, and a file still being filled is flushed every `FLUSH_BYTES`, so the disk writes
    while the CPU mixes instead of all at the end.
    """

    def __init__(self, merger: _Merger, writers: Sequence[PositionalWriter], jobs: Sequence[_Job],
                 workers: int, bar) -> None:
        self.merger, self.jobs, self.workers, self.bar = merger, list(jobs), workers, bar
        self.writers = list(writers)
        self._left = {id(w): 0 for w in writers}
        for job in jobs:
            self._left[id(job.writer)] += 1
        self._lock = threading.Lock()
        self._flusher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="merge-fsync")
        self._closing: list = []

    def _done(self, job: _Job, nbytes: int) -> None:
        w = job.writer
        with self._lock:
            self.bar.update(nbytes)
            self._left[id(w)] -= 1
            last = self._left[id(w)] == 0
            flush = not last and w.unflushed >= FLUSH_BYTES
            if flush:
                w.unflushed = 0
        if last:
            self._closing.append(self._flusher.submit(w.close))
        elif flush:
            self._flusher.submit(w.flush)

    def _run_one(self, i: int) -> None:
        # Ask the kernel to start reading a job that comes `workers` jobs later: with inputs on
        # disk, the reads then overlap the arithmetic instead of waiting piece by piece.
        if i + self.workers < len(self.jobs):
            self.merger.prefetch(self.jobs[i + self.workers])
        job = self.jobs[i]
        self._done(job, self.merger.run(job))

    def run(self) -> None:
        try:
            for w in self.writers:
                if self._left[id(w)] == 0:  # only empty tensors: nothing to wait for
                    self._closing.append(self._flusher.submit(w.close))
            for job in self.jobs[: self.workers]:
                self.merger.prefetch(job)
            if self.workers == 1:
                for i in range(len(self.jobs)):
                    self._run_one(i)
            else:
                pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="merge")
                try:
                    futures = [pool.submit(self._run_one, i) for i in range(len(self.jobs))]
                    wait(futures, return_when=FIRST_EXCEPTION)
                finally:  # a failure or Ctrl-C: drop the jobs not started, let running ones end
                    pool.shutdown(wait=True, cancel_futures=True)
                # Jobs start in order, so every job before a failed one has run: raising the
                # earliest failure names the same tensor a sequential merge would.
                for fut in futures:
                    if not fut.cancelled() and fut.exception() is not None:
                        raise fut.exception()
            for fut in self._closing:
                fut.result()
        except BaseException:
            self._flusher.shutdown(wait=True, cancel_futures=True)
            for w in self.writers:
                w.abort()
            raise
        self._flusher.shutdown(wait=True)


@contextlib.contextmanager
def _torch_threads(n: int | None):
    """Run with `n` torch intra-op threads (None: unchanged). The merge's worker threads already use
    every core; torch splitting each piece over its own thread pool as well only adds contention
    (measured 20–30 % slower). The setting is process-wide, so it is restored right after."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def write_merged(candidates: Sequence[str | os.PathLike[str] | Checkpoint], weights: Sequence[float],
                 target: Path, *, method: str = "linear", base: str | os.PathLike[str] | None = None,
                 scale: float = 1.0, density: float = 0.2, max_shard_bytes: int | None = None,
                 chunk_elements: int = DEFAULT_CHUNK_ELEMENTS, single_file_name: str | None = None,
                 workers: int | None = None, accumulate: str = DEFAULT_ACCUMULATE) -> MergeResult:
    """Write the merge into the existing empty folder `target` (no atomicity; see `merge_checkpoints`).

    `workers`: threads producing pieces (default: one per CPU core).
    `accumulate`: "float64" (default) or "float32".
    `single_file_name`: for bare `.safetensors` inputs, the output file name (default `model.safetensors`).
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    acc_dtype = accumulate_dtype(accumulate)
    ckpts = open_candidates(candidates)
    alpha = normalize_weights(weights, len(ckpts))
    if not 0.0 < density <= 1.0:
        raise ValueError(f"density: expected 0 < density ≤ 1, got {density}")
    base_ck: Checkpoint | None = None
    maps = [ck.weight_map() for ck in ckpts]
    _check_same_tensors(ckpts, maps, "weights")
    base_map = None
    if method != "linear":
        if base is None:
            raise ValueError(f"method {method!r} needs a base checkpoint (base=...)")
        base_ck = open_checkpoint(base)
        base_map = base_ck.weight_map()
        _check_same_tensors([ckpts[0], base_ck], [maps[0], base_map], "base weights")
    _stats_maps(ckpts)  # same statistics files, tensors and shapes everywhere
    ref = ckpts[0]
    layout = _output_layout(ref, maps[0], max_shard_bytes, single_file_name or MODEL_FILE)
    merger = _Merger(ckpts, alpha, method, base_ck, scale, density, chunk_elements, acc_dtype)
    files = [(target / out_name, keys, maps, base_map, method) for out_name, keys in layout.items()]
    result = MergeResult(out=target, format=ref.format, method=method, alpha=alpha.tolist(), accumulate=accumulate)
    writers: list[PositionalWriter] = []
    jobs: list[_Job] = []
    try:
        for spec in files:
            writer, file_jobs = merger.plan_file(*spec)
            writers.append(writer)
            jobs += file_jobs
    except BaseException:
        for writer in writers:
            writer.abort()
        raise
    total = sum(s.nbytes for w in writers for s in w.specs)
    workers = max(1, min(len(jobs) or 1, workers if workers is not None else (os.cpu_count() or 1)))
    with progress(total=total, desc="merge", unit="B", unit_scale=True) as bar, _torch_threads(1 if workers > 1 else None):
        _Scheduler(merger, writers, jobs, workers, bar).run()
    stats_tensors = sum(mix_stats_file([ck.root / name for ck in ckpts], alpha, target / name)
                        for name in ref.stats_files)
    files += [(target / name,) for name in ref.stats_files]
    result.files += [spec[0].name for spec in files]
    result.bytes_written = sum(spec[0].stat().st_size for spec in files)
    result.workers = workers
    if len(layout) > 1 or ref.index is not None:
        weight_map = {k: fname for fname, keys in layout.items() for k in keys}
        meta = dict((ref.index or {}).get("metadata", {}))
        meta["total_size"] = sum(ref.file(maps[0][k]).tensors[k].nbytes for k in weight_map)
        write_json(target / MODEL_INDEX_FILE, {"metadata": meta, "weight_map": weight_map})
        result.files.append(MODEL_INDEX_FILE)
    for name in ref.copied_files():
        src = ref.root / name
        if src.is_dir():
            shutil.copytree(src, target / name)
        else:
            shutil.copy2(src, target / name)
        result.copied_files.append(name)
    result.mixed_files = mix_assets([ck.root for ck in ckpts], alpha, target)
    for ck in [*ckpts, *([base_ck] if base_ck else [])]:
        ck.close()
    result.num_tensors = merger.mixed + merger.copied + stats_tensors
    result.mixed_tensors, result.copied_tensors = merger.mixed + stats_tensors, merger.copied
    result.seconds = time.perf_counter() - t0
    if ref.format == "chi0" and single_file_name is None:
        # The merge's own provenance, in place of the candidates' training logs it does not copy.
        write_result(target / MERGE_RESULT_FILE, "merge.checkpoint", {
            "candidates": [str(ck.path) for ck in ckpts], "alpha": result.alpha, "method": method,
            "base": None if base is None else str(base), "accumulate": accumulate,
            "mixed_tensors": result.mixed_tensors, "copied_tensors": result.copied_tensors})
        result.files.append(MERGE_RESULT_FILE)
    return result


def merge_checkpoints(candidates: Sequence[str | os.PathLike[str] | Checkpoint], weights: Sequence[float],
                      out: str | os.PathLike[str], *, method: str = "linear",
                      base: str | os.PathLike[str] | None = None, scale: float = 1.0, density: float = 0.2,
                      max_shard_bytes: int | None = None, chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
                      workers: int | None = None, accumulate: str = DEFAULT_ACCUMULATE,
                      overwrite: bool = False) -> MergeResult:
    """Merge `candidates` with `weights` into `out`, atomically, keeping the input format.

    `out` is a folder; when every candidate is a bare `.safetensors` file and `out` ends in
    `.safetensors`, `out` is written as a single file instead. A failed merge leaves nothing
    at `out` (and an existing `out` untouched). openpi JAX step folders (orbax `params/` + `assets/`) go to
    `chi0.arithmetic.orbax_io.merge_orbax_checkpoints` (linear merges only).
    """
    out = Path(out)
    if any(not isinstance(c, Checkpoint) and looks_like_openpi_step(c) for c in candidates):  # openpi JAX steps
        if method != "linear":
            raise ValueError(f"method {method!r}: not available for openpi JAX checkpoints (linear merges only)")
        return merge_orbax_checkpoints(candidates, weights, out, workers=workers, overwrite=overwrite)  # type: ignore[return-value]
    ckpts = open_candidates(candidates)
    if ckpts[0].single_file and out.suffix == ".safetensors":
        if out.exists() and not overwrite:
            raise FileExistsError(f"{out} already exists (pass overwrite=True to replace it)")
        with atomic_dir(out.with_name(f".{out.name}.merge"), overwrite=True) as tmp:
            result = write_merged(ckpts, weights, tmp, method=method, base=base, scale=scale, density=density,
                                  chunk_elements=chunk_elements, single_file_name=out.name, workers=workers,
                                  accumulate=accumulate)
            os.replace(tmp / out.name, out)
        shutil.rmtree(out.with_name(f".{out.name}.merge"), ignore_errors=True)
        result.out = out
        return result
    with atomic_dir(out, overwrite=overwrite) as tmp:
        result = write_merged(ckpts, weights, tmp, method=method, base=base, scale=scale, density=density,
                              max_shard_bytes=max_shard_bytes, chunk_elements=chunk_elements, workers=workers,
                              accumulate=accumulate)
    result.out = out
    return result


# ---------------------------------------------------------------------------------------------
# The naive merge: load every candidate fully. A baseline for the benchmark and the tests.


def load_tensors(ck: Checkpoint, files: Sequence[str]) -> dict[str, torch.Tensor]:
    tensors: dict[str, torch.Tensor] = {}
    for name in files:
        tensors.update(load_file(str(ck.root / name)))
    return tensors


def merge_naive(candidates: Sequence[str | os.PathLike[str]], weights: Sequence[float],
                out: str | os.PathLike[str], *, accumulate: str = DEFAULT_ACCUMULATE) -> Path:
    """Linear merge holding every candidate in memory (what a simple script does). Baseline only.

    Same arithmetic as the streaming merge, on whole tensors at once."""
    acc_dtype = accumulate_dtype(accumulate)
    ckpts = open_candidates(candidates)
    alpha = normalize_weights(weights, len(ckpts)).tolist()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ref = ckpts[0]
    groups = [(ref.weight_files, True), *(([f], False) for f in ref.stats_files)]
    everything = [[load_tensors(ck, ck.weight_files if is_weights else files) for ck in ckpts]
                  for files, is_weights in groups]
    for (files, is_weights), states in zip(groups, everything):
        merged = {}
        if not is_weights:
            merged = mix_flat_stats(states, alpha)
        for k, t in states[0].items():
            if not is_weights:
                break
            if t.is_floating_point():
                merged[k] = mix_tensors([s[k] for s in states], alpha, t.dtype, acc_dtype)
            else:
                merged[k] = t
        wmap = ref.weight_map() if files is ref.weight_files else {k: files[0] for k in merged}
        for fname in files:
            part = {k: merged[k] for k, f in wmap.items() if f == fname and k in merged}
            save_file(part, str(out / (MODEL_FILE if ref.single_file else fname)))
    return out
