"""Streaming weight merging: θ = Σ αᵢ θᵢ, tensor by tensor, piece by piece.

Why streaming: real candidates are billions of parameters. Each output tensor is produced
from element ranges of the same tensor in every candidate (`chunk_elements` each) and
written straight into an output safetensors file whose header was written first, so peak
memory is a few chunk buffers — never a whole candidate.

Accumulation is float64 (as the reference averages in float64) and the result is cast back
to each tensor's own dtype. Integer and bool tensors (step counters, index buffers) are not
averaged: they must be identical across candidates and are copied. Normalisation statistics
files are mixed linearly with the same α whatever the weight method.

Methods: `linear` (θ = Σ αᵢθᵢ), and, relative to a base checkpoint, `task_arithmetic`
(θ = θ_b + λ Σ αᵢ(θᵢ − θ_b)) and `ties` (trim each task vector to its top-`density` magnitudes,
elect a sign per element, average the agreeing values with weights α, θ = θ_b + λ·τ).
"""

from __future__ import annotations

import math
import os
import shutil
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from chi0.arithmetic.checkpoint import INDEX_NAME, WEIGHTS_NAME, Checkpoint, open_checkpoint
from chi0.arithmetic.safetensors_io import (
    DTYPES,
    StreamingWriter,
    TensorSpec,
    data_order,
    element_ranges,
    is_float,
)
from chi0.utils import atomic_dir, get_logger, progress, write_json

log = get_logger(__name__)

METHODS = ("linear", "task_arithmetic", "ties")
# Elements per piece: the float64 accumulator and scratch (2 × 256 KiB) stay in the CPU cache, which
# makes the mix several times faster than with large pieces; Python overhead per piece stays small.
DEFAULT_CHUNK_ELEMENTS = 32768
RELEASE_EVERY = 16  # pieces between madvise calls: ~2 MiB of float32 per candidate resident at most


def normalize_weights(weights: Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    """Check `weights` (n of them, finite, ≥ 0, positive sum) and scale them to sum to 1."""
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.size != n:
        raise ValueError(f"weights: expected {n} values (one per candidate), got {w.size}")
    if not np.all(np.isfinite(w)):
        raise ValueError(f"weights: must be finite, got {w.tolist()}")
    if np.any(w < 0):
        raise ValueError(f"weights: must be ≥ 0, got {w.tolist()}")
    total = float(w.sum())
    if not total > 0:
        raise ValueError(f"weights: must not sum to zero, got {w.tolist()}")
    return w / total


# ---------------------------------------------------------------------------------------------
# The arithmetic on one piece of one tensor (shared by the streaming and the naive merge, so
# the two agree bit for bit).


def linear_mix(parts: Sequence[torch.Tensor | None], alpha: Sequence[float], out_dtype: torch.dtype
               ) -> torch.Tensor:
    """Σ αᵢ partsᵢ accumulated in float64, cast to `out_dtype`.

    Each term is added as `acc.add_(part, alpha=αᵢ)` onto float64 zeros (one pass per candidate,
    the part converted on the fly). Zero-weight parts are skipped, so a one-hot α reproduces a
    candidate exactly (0 + 1·θ), even next to a candidate holding inf/NaN.
    """
    n = next(p.numel() for p, a in zip(parts, alpha) if a != 0.0 and p is not None)
    acc = torch.zeros(n, dtype=torch.float64)
    for part, a in zip(parts, alpha):
        if a != 0.0:
            acc.add_(part.reshape(-1), alpha=float(a))
    return acc.to(out_dtype)


class ScratchMixer:
    """`linear_mix` into reused buffers: the same kernels (so the same bits), no allocation per piece."""

    def __init__(self) -> None:
        self._acc = torch.empty(0, dtype=torch.float64)
        self._out: dict[torch.dtype, torch.Tensor] = {}

    def mix(self, parts: Sequence[torch.Tensor | None], alpha: Sequence[float], out_dtype: torch.dtype
            ) -> torch.Tensor:
        n = next(p.numel() for p, a in zip(parts, alpha) if a != 0.0 and p is not None)
        if self._acc.numel() < n:
            self._acc = torch.empty(n, dtype=torch.float64)
        acc = self._acc[:n]
        acc.zero_()
        for part, a in zip(parts, alpha):
            if a != 0.0:
                acc.add_(part, alpha=float(a))
        out = self._out.get(out_dtype)
        if out is None or out.numel() < n:
            out = self._out[out_dtype] = torch.empty(n, dtype=out_dtype)
        out = out[:n]
        out.copy_(acc)
        return out


def task_arithmetic_mix(base: torch.Tensor, parts: Sequence[torch.Tensor], alpha: Sequence[float],
                        scale: float, out_dtype: torch.dtype) -> torch.Tensor:
    """θ_b + λ Σ αᵢ(θᵢ − θ_b) in float64 (α sums to 1, so Σ αᵢθᵢ − θ_b is the mixed task vector)."""
    b = base.to(torch.float64)
    mixed = linear_mix(parts, alpha, torch.float64)
    return mixed.sub_(b).mul_(float(scale)).add_(b).to(out_dtype)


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


@dataclass
class MergeResult:
    """What a merge wrote, for reports and summary lines."""

    out: Path
    format: str
    method: str
    alpha: list[float]
    num_tensors: int = 0
    mixed_tensors: int = 0
    copied_tensors: int = 0
    bytes_written: int = 0
    seconds: float = 0.0
    files: list[str] = field(default_factory=list)
    copied_files: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items()}


def _output_layout(ref: Checkpoint, ref_map: dict[str, str], max_shard_bytes: int | None,
                   single_name: str = WEIGHTS_NAME) -> dict[str, list[str]]:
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
        return {WEIGHTS_NAME: shards[0]}
    n = len(shards)
    return {f"model-{i + 1:05d}-of-{n:05d}.safetensors": keys for i, keys in enumerate(shards)}


class _Merger:
    """Holds the opened candidates and writes merged safetensors files into a folder."""

    def __init__(self, ckpts: Sequence[Checkpoint], alpha: np.ndarray, method: str, base: Checkpoint | None,
                 scale: float, density: float, chunk_elements: int) -> None:
        self.ckpts, self.alpha, self.method = list(ckpts), [float(a) for a in alpha], method
        self.base, self.scale, self.density, self.chunk = base, scale, density, chunk_elements
        self.mixed = self.copied = self.bytes = 0
        self._local = threading.local()  # one set of scratch buffers per worker thread
        self._lock = threading.Lock()

    @property
    def mixer(self) -> ScratchMixer:
        if not hasattr(self._local, "mixer"):
            self._local.mixer = ScratchMixer()
        return self._local.mixer

    def _count(self, **kw: int) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self, k, getattr(self, k) + v)

    def write_file(self, path: Path, keys: Sequence[str], maps: Sequence[dict[str, str]],
                   base_map: dict[str, str] | None, method: str, bar) -> None:
        ref = self.ckpts[0].file(maps[0][keys[0]]) if keys else None
        specs = []
        for k in keys:
            info = self.ckpts[0].file(maps[0][k]).tensors[k]
            specs.append(TensorSpec(k, info.dtype, info.shape))
        metadata = ref.metadata if ref is not None else None
        writer = StreamingWriter(path, data_order(specs), metadata)
        try:
            for spec in writer.specs:
                self._write_tensor(writer, spec, maps, base_map, method)
                bar.update(spec.nbytes)
            writer.close()
        except BaseException:
            writer.abort()
            raise
        self._count(bytes=path.stat().st_size)

    def _sources(self, key: str, maps: Sequence[dict[str, str]]):
        return [ck.file(m[key]) for ck, m in zip(self.ckpts, maps)]

    def _write_tensor(self, writer: StreamingWriter, spec: TensorSpec, maps, base_map, method: str) -> None:
        sources = self._sources(spec.name, maps)
        base_src = self.base.file(base_map[spec.name]) if (base_map is not None and method != "linear") else None
        info = sources[0].tensors[spec.name]
        dtype = DTYPES[spec.dtype]
        if not is_float(spec.dtype):
            others = [*sources[1:], *([base_src] if base_src is not None else [])]
            for start, stop in element_ranges(info.numel, self.chunk):
                first = sources[0].view_flat(spec.name, start, stop)
                for src in others:
                    if not torch.equal(first, src.view_flat(spec.name, start, stop)):
                        raise ValueError(f"{spec.dtype} tensor {spec.name!r} differs between "
                                         f"{sources[0].path} and {src.path}; integer/bool tensors must be "
                                         "identical across candidates")
                writer.write(first)
                del first
                for src in (sources[0], *others):
                    src.release(spec.name, start, stop)
            self._count(copied=1)
            return
        self._count(mixed=1)
        if method == "ties":
            parts = [s.read(spec.name) for s in sources]
            writer.write(ties_mix(base_src.read(spec.name), parts, self.alpha, self.scale, self.density, dtype))
            return
        used = [s for s, a in zip(sources, self.alpha) if a != 0.0]
        if base_src is not None:
            used.append(base_src)
        released = 0
        for start, stop in element_ranges(info.numel, self.chunk):
            parts = [s.view_flat(spec.name, start, stop) if a != 0.0 else None
                     for s, a in zip(sources, self.alpha)]
            if method == "task_arithmetic":
                base_part = base_src.view_flat(spec.name, start, stop)
                out = task_arithmetic_mix(base_part, [p if p is not None else base_part for p in parts],
                                          self.alpha, self.scale, dtype)
            else:
                out = self.mixer.mix(parts, self.alpha, dtype)
            writer.write(out)
            del parts
            if stop - released >= RELEASE_EVERY * self.chunk or stop == info.numel:
                for s in used:  # keep RSS at the pieces in flight
                    s.release(spec.name, released, stop)
                released = stop


def write_merged(candidates: Sequence[str | os.PathLike[str] | Checkpoint], weights: Sequence[float],
                 target: Path, *, method: str = "linear", base: str | os.PathLike[str] | None = None,
                 scale: float = 1.0, density: float = 0.2, max_shard_bytes: int | None = None,
                 chunk_elements: int = DEFAULT_CHUNK_ELEMENTS, single_file_name: str | None = None,
                 workers: int | None = None) -> MergeResult:
    """Write the merge into the existing empty folder `target` (no atomicity; see `merge_checkpoints`).

    `workers`: output files written in parallel (default: one per CPU core, at most one per file).

    `single_file_name`: for bare `.safetensors` inputs, the output file name (default `model.safetensors`).
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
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
    stats = _stats_maps(ckpts)
    ref = ckpts[0]
    layout = _output_layout(ref, maps[0], max_shard_bytes, single_file_name or WEIGHTS_NAME)
    merger = _Merger(ckpts, alpha, method, base_ck, scale, density, chunk_elements)
    total = sum(ref.file(maps[0][k]).tensors[k].nbytes for keys in layout.values() for k in keys)
    total += sum(ref.file(name).tensors[k].nbytes for name in ref.stats_files for k in ref.file(name).tensors)
    result = MergeResult(out=target, format=ref.format, method=method, alpha=alpha.tolist())
    jobs = [(target / out_name, keys, maps, base_map, method) for out_name, keys in layout.items()]
    jobs += [(target / name, list(smaps[0]), smaps, None, "linear") for name, smaps in zip(ref.stats_files, stats)]
    workers = max(1, min(len(jobs), workers if workers is not None else (os.cpu_count() or 1)))
    with progress(total=total, desc="merge", unit="B", unit_scale=True) as bar:
        if workers == 1:
            for job in jobs:
                merger.write_file(*job, bar)
        else:
            # Output files are independent: write them in parallel (the arithmetic and the file I/O
            # release the GIL), each worker streaming its own file piece by piece.
            with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="merge") as pool:
                for fut in [pool.submit(merger.write_file, *job, bar) for job in jobs]:
                    fut.result()
    result.files += [job[0].name for job in jobs]
    if len(layout) > 1 or ref.index is not None:
        weight_map = {k: fname for fname, keys in layout.items() for k in keys}
        meta = dict((ref.index or {}).get("metadata", {}))
        meta["total_size"] = sum(ref.file(maps[0][k]).tensors[k].nbytes for k in weight_map)
        write_json(target / INDEX_NAME, {"metadata": meta, "weight_map": weight_map})
        result.files.append(INDEX_NAME)
    for name in ref.copied_files():
        src = ref.root / name
        if src.is_dir():
            shutil.copytree(src, target / name)
        else:
            shutil.copy2(src, target / name)
        result.copied_files.append(name)
    for ck in [*ckpts, *([base_ck] if base_ck else [])]:
        ck.close()
    result.num_tensors = merger.mixed + merger.copied
    result.mixed_tensors, result.copied_tensors = merger.mixed, merger.copied
    result.bytes_written = merger.bytes
    result.seconds = time.perf_counter() - t0
    return result


def merge_checkpoints(candidates: Sequence[str | os.PathLike[str] | Checkpoint], weights: Sequence[float],
                      out: str | os.PathLike[str], *, method: str = "linear",
                      base: str | os.PathLike[str] | None = None, scale: float = 1.0, density: float = 0.2,
                      max_shard_bytes: int | None = None, chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
                      workers: int | None = None, overwrite: bool = False) -> MergeResult:
    """Merge `candidates` with `weights` into `out`, atomically, keeping the input format.

    `out` is a folder; when every candidate is a bare `.safetensors` file and `out` ends in
    `.safetensors`, `out` is written as a single file instead. A failed merge leaves nothing
    at `out` (and an existing `out` untouched).
    """
    out = Path(out)
    ckpts = open_candidates(candidates)
    if ckpts[0].single_file and out.suffix == ".safetensors":
        if out.exists() and not overwrite:
            raise FileExistsError(f"{out} already exists (pass overwrite=True to replace it)")
        with atomic_dir(out.with_name(f".{out.name}.merge"), overwrite=True) as tmp:
            result = write_merged(ckpts, weights, tmp, method=method, base=base, scale=scale, density=density,
                                  chunk_elements=chunk_elements, single_file_name=out.name, workers=workers)
            os.replace(tmp / out.name, out)
        shutil.rmtree(out.with_name(f".{out.name}.merge"), ignore_errors=True)
        result.out = out
        return result
    with atomic_dir(out, overwrite=overwrite) as tmp:
        result = write_merged(ckpts, weights, tmp, method=method, base=base, scale=scale, density=density,
                              max_shard_bytes=max_shard_bytes, chunk_elements=chunk_elements, workers=workers)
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
                out: str | os.PathLike[str]) -> Path:
    """Linear merge holding every candidate in memory (what a simple script does). Baseline only."""
    ckpts = open_candidates(candidates)
    alpha = normalize_weights(weights, len(ckpts)).tolist()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ref = ckpts[0]
    groups = [(ref.weight_files, True), *(([f], False) for f in ref.stats_files)]
    everything = [[load_tensors(ck, ck.weight_files if is_weights else files) for ck in ckpts]
                  for files, is_weights in groups]
    for (files, _), states in zip(groups, everything):
        merged = {}
        for k, t in states[0].items():
            if t.is_floating_point():
                merged[k] = linear_mix([s[k].reshape(-1) for s in states], alpha, t.dtype).reshape(t.shape)
            else:
                merged[k] = t
        wmap = ref.weight_map() if files is ref.weight_files else {k: files[0] for k in merged}
        for fname in files:
            part = {k: merged[k] for k, f in wmap.items() if f == fname and k in merged}
            save_file(part, str(out / (WEIGHTS_NAME if ref.single_file else fname)))
    return out
