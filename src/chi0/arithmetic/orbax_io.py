"""openpi JAX checkpoints (orbax) for Model Arithmetic: recognise, check, read and stream-merge them.

openpi (and χ0's reference release, an openpi fork) saves a training step as a folder:

- `<step>/params/` — an orbax PyTree checkpoint (OCDBT + zarr through tensorstore) of `{"params": tree}`,
  bf16 and fp32 arrays (`PaliGemma/llm/layers/...`, `action_in_proj/...`; leaves may end in `value`,
  as `nnx.State` writes them);
- `<step>/assets/<asset_id>/norm_stats.json` — the normalisation statistics;
- often `<step>/train_state/` — optimizer state, which a merge neither needs nor copies.

Why a streaming writer: a π0.5 `params/` is ~6 GB in bf16 and a merge reads n of them. Orbax itself writes
the merged checkpoint (its `_METADATA`, OCDBT manifests, commit marker), so it restores with plain
`orbax.checkpoint`; but each leaf handed to orbax is a `LazyMix` that `StreamingHandler` fills chunk by
chunk: for every chunk of the output array it reads the same box of every candidate through tensorstore,
sums Σ αᵢθᵢ in float64 and casts back to the leaf's dtype (bf16 stays bf16). Peak memory is a few
chunks per worker plus each candidate's decoded input chunk, never a whole candidate. Leaves are recorded
as numpy arrays (`value_type` `np.ndarray`), which `orbax` (and openpi's `restore_params`) restore as
`np.ndarray` or `jax.Array`, as asked.

jax, orbax and tensorstore are the optional extra `chi0[jax]`: every import of them sits inside the
function that needs it, so chi0 without the extra still imports this module (to recognise the folder and
say what to install).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chi0.arithmetic.merge import MergeResult, normalize_weights
from chi0.arithmetic.stats_mix import NORM_STATS_NAME, mix_assets
from chi0.utils import atomic_dir, get_logger, progress, refuse_output_over_inputs, write_result

log = get_logger(__name__)

FORMAT = "openpi"
PARAMS_DIR = "params"
ASSETS_DIR = "assets"
TRAIN_STATE_DIR = "train_state"
ORBAX_MARKERS = ("_METADATA", "_CHECKPOINT_METADATA", "manifest.ocdbt")
MERGE_RESULT_FILE = "merge_result.json"
# Target bytes of one output chunk: the unit of work (read n boxes, mix, write one chunk). Large enough that
# tensorstore's per-chunk cost is small next to the copying, small enough that a few per worker stay cheap.
DEFAULT_CHUNK_BYTES = 16 << 20
WHOLE_ARRAY_BYTES = 64 << 20  # an array stored as one chunk up to this size is merged (and written) in one piece
MAX_CACHE_BYTES = 4 << 30  # decoded input chunks kept for the output chunks inside them
INSTALL_HINT = "pip install 'chi0[jax]' (jax[cpu] and orbax-checkpoint)"


def import_orbax() -> Any:
    """`orbax.checkpoint`, or one clear line saying how to install the optional extra."""
    try:
        import orbax.checkpoint as ocp  # optional extra chi0[jax]: only openpi JAX checkpoints need it
    except ImportError as exc:
        raise ValueError(f"openpi JAX (orbax) checkpoints need the optional extra: {INSTALL_HINT} ({exc})") from None
    return ocp


def looks_like_openpi_step(path: str | os.PathLike[str]) -> bool:
    """True for a folder with `params/`, or one that an openpi user would call a step folder (an `assets/`
    or `train_state/` beside no safetensors weights, or orbax's own marker files)."""
    p = Path(path)
    if not p.is_dir():
        return False
    if (p / PARAMS_DIR).is_dir():
        return True
    if (p / "model.safetensors").is_file() or (p / "model.safetensors.index.json").is_file():
        return False
    return (p / TRAIN_STATE_DIR).is_dir() or any((p / m).exists() for m in ORBAX_MARKERS) or (
        (p / ASSETS_DIR).is_dir() and any((p / ASSETS_DIR).rglob(NORM_STATS_NAME)))


@dataclass(frozen=True)
class LeafInfo:
    """One array of the params tree: where it is in the tree and in the tensorstore kvstore."""

    keypath: tuple[str, ...]  # ("params", "PaliGemma", "llm", ...)
    name: str  # orbax's parameter name, "params.PaliGemma.llm...."
    shape: tuple[int, ...]
    dtype: np.dtype

    @property
    def key(self) -> str:
        return "/".join(self.keypath)

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize


@dataclass
class OrbaxCheckpoint:
    """An openpi step folder opened for a merge (metadata only: no array is read here)."""

    path: Path
    params_dir: Path
    leaves: list[LeafInfo]
    tree: Any  # orbax's metadata tree (nested dicts), the structure handed back to orbax when saving
    use_ocdbt: bool
    use_zarr3: bool
    format: str = FORMAT
    _stores: dict[str, Any] = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def root(self) -> Path:
        return self.path

    def norm_stats_files(self) -> list[str]:
        """`assets/<asset_id>/norm_stats.json` paths, relative to the step folder."""
        assets = self.path / ASSETS_DIR
        return sorted(str(p.relative_to(self.path)) for p in assets.rglob(NORM_STATS_NAME)) if assets.is_dir() else []

    def spec(self, leaf: LeafInfo) -> dict[str, Any]:
        """The tensorstore spec that reads `leaf` (what orbax itself opens)."""
        driver = "zarr3" if self.use_zarr3 else "zarr"
        if self.use_ocdbt:
            kv = {"driver": "ocdbt", "base": f"file://{self.params_dir}", "path": leaf.name}
        else:
            kv = {"driver": "file", "path": str(self.params_dir / leaf.name)}
        return {"driver": driver, "kvstore": kv, "recheck_cached_data": False, "recheck_cached_metadata": False}

    def store(self, leaf: LeafInfo, context: Any) -> Any:
        """The opened tensorstore of `leaf` (opened once, shared by every thread)."""
        import tensorstore as ts  # optional extra chi0[jax]

        with self._lock:
            t = self._stores.get(leaf.key)
            if t is None:
                try:
                    t = ts.open(self.spec(leaf), open=True, read=True, context=context).result()
                except Exception as exc:
                    raise ValueError(f"{self.params_dir}: array {leaf.key!r} cannot be read ({exc})") from None
                self._stores[leaf.key] = t
            return t

    def close(self) -> None:
        self._stores.clear()


def _metadata(ocp: Any, params_dir: Path) -> tuple[Any, bool]:
    """(metadata tree, whether the arrays are zarr3)."""
    with ocp.PyTreeCheckpointer() as ckptr:
        md = ckptr.metadata(params_dir)
    # orbax ≥ 0.11 wraps the tree in StepMetadata/TreeMetadata; older versions return the tree itself
    md = getattr(md, "item_metadata", md)
    return getattr(md, "tree", md), bool(getattr(md, "use_zarr3", False))


def _flatten(tree: Any, prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    if isinstance(tree, dict):
        for k in tree:
            yield from _flatten(tree[k], (*prefix, str(k)))
    elif isinstance(tree, list | tuple):
        for i, v in enumerate(tree):
            yield from _flatten(v, (*prefix, str(i)))
    else:
        yield prefix, tree


def open_orbax(path: str | os.PathLike[str]) -> OrbaxCheckpoint:
    """Open an openpi step folder: `params/` must be an orbax PyTree checkpoint of arrays."""
    step = Path(path)
    params = step / PARAMS_DIR
    if not params.is_dir() and any((step / m).exists() for m in ORBAX_MARKERS) and not (step / ASSETS_DIR).is_dir():
        raise ValueError(f"{step}: is an orbax checkpoint itself; pass its step folder (the parent, holding "
                         f"{PARAMS_DIR}/ and assets/)")
    if not params.is_dir():
        raise FileNotFoundError(f"{step}: openpi step folder without {PARAMS_DIR}/ (expected {PARAMS_DIR}/, an orbax "
                                "checkpoint, beside assets/)")
    if not any((params / m).exists() for m in ORBAX_MARKERS):
        raise ValueError(f"{params}: not an orbax checkpoint (expected one of {', '.join(ORBAX_MARKERS)})")
    ocp = import_orbax()
    try:
        tree, use_zarr3 = _metadata(ocp, params)
    except Exception as exc:
        raise ValueError(f"{params}: orbax cannot read its metadata ({type(exc).__name__}: {exc})") from None
    leaves = []
    for keypath, meta in _flatten(tree):
        shape, dtype, name = getattr(meta, "shape", None), getattr(meta, "dtype", None), getattr(meta, "name", None)
        if shape is None or dtype is None or name is None:
            raise ValueError(f"{params}: leaf {'/'.join(keypath)!r} is a {type(meta).__name__}, expected an array "
                             "(openpi params hold arrays only)")
        leaves.append(LeafInfo(keypath, str(name), tuple(int(d) for d in shape), np.dtype(dtype)))
    if not leaves:
        raise ValueError(f"{params}: the params tree holds no arrays")
    use_ocdbt = (params / "manifest.ocdbt").is_file()
    return OrbaxCheckpoint(step, params, leaves, tree, use_ocdbt, use_zarr3)


def open_orbax_candidates(candidates: Sequence[str | os.PathLike[str] | OrbaxCheckpoint]) -> list[OrbaxCheckpoint]:
    """Open every candidate and check that they hold the same tree, shapes and dtypes."""
    if len(candidates) < 1:
        raise ValueError("candidates: need at least one checkpoint")
    ckpts = [c if isinstance(c, OrbaxCheckpoint) else open_orbax(c) for c in candidates]
    check_same_trees(ckpts)
    return ckpts


def check_same_trees(ckpts: Sequence[OrbaxCheckpoint]) -> None:
    """Same keys, shapes and dtypes in every candidate; else one line naming the first differing key."""
    ref = ckpts[0]
    ref_leaves = {leaf.key: leaf for leaf in ref.leaves}
    for ck in ckpts[1:]:
        leaves = {leaf.key: leaf for leaf in ck.leaves}
        if leaves.keys() != ref_leaves.keys():
            diff = sorted(leaves.keys() ^ ref_leaves.keys())[0]
            has, lacks = (ref, ck) if diff in ref_leaves else (ck, ref)
            raise ValueError(f"params trees differ: key {diff!r} is in {has.params_dir} but not in {lacks.params_dir} "
                             f"({len(leaves.keys() ^ ref_leaves.keys())} keys differ)")
        for key, a in ref_leaves.items():
            b = leaves[key]
            if a.shape != b.shape:
                raise ValueError(f"params {key!r} has shape {list(a.shape)} in {ref.params_dir} but {list(b.shape)} "
                                 f"in {ck.params_dir}")
            if a.dtype != b.dtype:
                raise ValueError(f"params {key!r} has dtype {a.dtype} in {ref.params_dir} but {b.dtype} in "
                                 f"{ck.params_dir}; candidates must share dtypes")
    names = [set(ck.norm_stats_files()) for ck in ckpts]
    for ck, have in zip(ckpts, names):
        missing = sorted(set().union(*names) - have)
        if missing:
            other = next(c for c, h in zip(ckpts, names) if missing[0] in h)
            raise FileNotFoundError(f"{ck.path / missing[0]}: not found ({other.path} has it; norm stats are mixed "
                                    "across candidates, so every candidate needs the same assets)")


# ---------------------------------------------------------------------------------------------------
# Arithmetic: one function for the streamed chunks, the in-memory mixes of the α search and the naive
# merge, so that all three agree bit for bit.


def is_mixed(dtype: np.dtype) -> bool:
    """Floating leaves are mixed; integer and bool leaves must be identical and are copied."""
    return np.issubdtype(dtype, np.floating) or dtype.kind == "V" or "float" in dtype.name


BLOCK_ELEMENTS = 1 << 20  # float64 work buffers per thread: 8 MB each, reused (fresh big arrays cost page faults)
_LOCAL = threading.local()


def _work_buffers() -> tuple[np.ndarray, np.ndarray]:
    bufs = getattr(_LOCAL, "bufs", None)
    if bufs is None:
        bufs = _LOCAL.bufs = (np.empty(BLOCK_ELEMENTS, np.float64), np.empty(BLOCK_ELEMENTS, np.float64))
    return bufs


def mix_arrays(parts: Sequence[np.ndarray], alpha: Sequence[float], dtype: np.dtype) -> np.ndarray:
    """Σ αᵢ partsᵢ in float64, cast back to `dtype` (round to nearest even; bf16 stays bf16).

    Terms are added in order, each converted, scaled and added as separate IEEE operations, block by block in
    reused buffers — the same value as `sum(a * p.astype(float64) for ...).astype(dtype)`, without a float64
    copy of the whole array. Only non-zero weights take part, so a one-hot α reproduces that candidate exactly."""
    used = [(np.asarray(p).reshape(-1), float(a)) for p, a in zip(parts, alpha) if a != 0.0]
    shape = np.shape(parts[0])
    size = used[0][0].size
    out = np.empty(size, dtype=dtype)
    acc_buf, tmp_buf = _work_buffers()
    for start in range(0, size, BLOCK_ELEMENTS):
        stop = min(size, start + BLOCK_ELEMENTS)
        acc, tmp = acc_buf[: stop - start], tmp_buf[: stop - start]
        np.copyto(acc, used[0][0][start:stop], casting="unsafe")
        acc *= used[0][1]
        for flat, a in used[1:]:
            np.copyto(tmp, flat[start:stop], casting="unsafe")
            tmp *= a
            acc += tmp
        np.copyto(out[start:stop], acc, casting="unsafe")
    return out.reshape(shape)


def mix_or_copy(parts: Sequence[np.ndarray], alpha: Sequence[float], dtype: np.dtype, where: Callable[[], str]
                ) -> np.ndarray:
    if is_mixed(dtype):
        return mix_arrays(parts, alpha, dtype)
    for p in parts[1:]:
        if not np.array_equal(parts[0], p):
            raise ValueError(f"{where()}: {dtype} array differs between candidates; integer/bool arrays must be "
                             "identical across candidates")
    return np.asarray(parts[0])


# ---------------------------------------------------------------------------------------------------
# The streaming writer: orbax writes the checkpoint, our handler fills each array chunk by chunk.


class LazyMix:
    """A leaf orbax is asked to save: the shape and dtype of an output array and how to compute any box of it."""

    def __init__(self, leaf: LeafInfo, compute: Callable[[tuple[slice, ...]], np.ndarray]) -> None:
        self.leaf, self.compute = leaf, compute
        self.shape, self.dtype = leaf.shape, leaf.dtype
        self.ndim, self.size = len(leaf.shape), int(np.prod(leaf.shape, dtype=np.int64))

    def __deepcopy__(self, memo: dict) -> LazyMix:
        return self  # holds no data: nothing to guard against concurrent modification


def chunk_boxes(shape: Sequence[int], chunk: Sequence[int]) -> Iterator[tuple[slice, ...]]:
    """Every box of the chunk grid of an array of `shape` (the last box of each axis shorter)."""
    if not shape:
        yield ()
        return
    for starts in itertools.product(*(range(0, s, max(1, c)) for s, c in zip(shape, chunk))):
        yield tuple(slice(a, min(a + max(1, c), s)) for a, c, s in zip(starts, chunk, shape))


class _Abort:
    """Shared by the handler's pieces: stop at the next chunk once the merge fails or is interrupted, and let
    the caller wait until no chunk is in flight before it deletes the temporary folder."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._inflight = 0
        self._cond = threading.Condition()

    def enter(self) -> None:
        with self._cond:
            if self.event.is_set():
                raise RuntimeError("merge interrupted")
            self._inflight += 1

    def leave(self) -> None:
        with self._cond:
            self._inflight -= 1
            self._cond.notify_all()

    def stop_and_wait(self, timeout: float = 60.0) -> None:
        self.event.set()
        with self._cond:
            self._cond.wait_for(lambda: self._inflight == 0, timeout=timeout)


def _streaming_handler(workers: int, abort: _Abort, on_bytes: Callable[[int], None]) -> Any:
    """A `NumpyHandler` whose writes compute each chunk on demand (`LazyMix`) instead of holding the array."""
    import tensorstore as ts  # optional extra chi0[jax]
    from orbax.checkpoint import type_handlers

    class StreamingHandler(type_handlers.NumpyHandler):
        def __init__(self) -> None:
            try:
                super().__init__(deepcopy_host_arrays=False)  # a LazyMix holds no data to copy
            except TypeError:  # orbax < 0.12 has no such option (and copies nothing)
                super().__init__()
            self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="merge")
            self._sem: dict[int, tuple[asyncio.Semaphore, asyncio.Semaphore]] = {}

        def typestr(self) -> str:
            return "np.ndarray"  # what orbax records, so the standard handlers restore the leaf

        def _semaphores(self) -> tuple[asyncio.Semaphore, asyncio.Semaphore]:
            """(chunks in flight, chunks being read and mixed), both `workers`: they bound the memory. (Letting a
            chunk's write overlap the next read, 2×workers in flight, measured no faster on 2 busy cores and
            raised the benchmark's peak RSS from 0.28 to 0.34 of the naive merge's.)"""
            loop = id(asyncio.get_running_loop())
            if loop not in self._sem:
                self._sem[loop] = (asyncio.Semaphore(workers), asyncio.Semaphore(workers))
            return self._sem[loop]

        async def _open_and_write(self, value: Any, tspec: dict[str, Any], ts_context: Any) -> None:
            if not isinstance(value, LazyMix):
                return await super()._open_and_write(value, tspec, ts_context)
            t = await ts.open(ts.Spec(tspec), create=True, open=True, context=ts_context)
            chunk = tuple(t.chunk_layout.write_chunk.shape or value.shape)
            loop = asyncio.get_running_loop()
            inflight, computing = self._semaphores()

            async def one(box: tuple[slice, ...]) -> None:
                async with inflight:
                    abort.enter()
                    try:
                        async with computing:
                            piece = await loop.run_in_executor(self.pool, value.compute, box)
                        await t[box].write(piece)
                        on_bytes(piece.nbytes)
                    finally:
                        abort.leave()

            await asyncio.gather(*(one(box) for box in chunk_boxes(value.shape, chunk)))
            return None

    return StreamingHandler()


def _input_chunks(ck: OrbaxCheckpoint) -> dict[str, tuple[int, ...]]:
    """Each array's stored chunk shape (zarr metadata only: nothing is decoded)."""
    import tensorstore as ts  # optional extra chi0[jax]

    out = {}
    for leaf in ck.leaves:
        try:
            t = ts.open(ck.spec(leaf), open=True, read=True).result()
        except Exception as exc:
            raise ValueError(f"{ck.params_dir}: array {leaf.key!r} cannot be read ({exc})") from None
        out[leaf.key] = tuple(t.chunk_layout.read_chunk.shape or leaf.shape)
    return out


def _plan_chunks(ck: OrbaxCheckpoint, n: int, chunk_bytes: int, workers: int) -> tuple[dict[str, int], int]:
    """(output chunk bytes per array, read cache bytes).

    An array stored as one chunk of at most `WHOLE_ARRAY_BYTES` (what orbax writes from one device) is
    written as one chunk too: each candidate's chunk is decoded once and the output keeps the input's layout.
    Larger or sharded arrays get output chunks of `chunk_bytes`, read through a cache that holds the decoded
    input chunks of every candidate for each worker (capped at `MAX_CACHE_BYTES`: beyond it an input chunk
    is decoded again per output chunk, slower but within memory)."""
    chunks = _input_chunks(ck)
    out, cached = {}, 0
    for leaf in ck.leaves:
        whole = chunks[leaf.key] == leaf.shape
        if whole and leaf.nbytes <= max(chunk_bytes, WHOLE_ARRAY_BYTES):
            out[leaf.key] = max(leaf.nbytes, 1)
        else:
            out[leaf.key] = int(chunk_bytes)
            chunk = int(np.prod(chunks[leaf.key], dtype=np.int64)) * leaf.dtype.itemsize
            cached = max(cached, chunk)
    cache = min(MAX_CACHE_BYTES, max(16 << 20, cached * n * (workers + 1)))
    return out, cache


def _read_context(cache_bytes: int) -> Any:
    import tensorstore as ts  # optional extra chi0[jax]

    return ts.Context({"cache_pool": {"total_bytes_limit": int(cache_bytes)}, "data_copy_concurrency": {"limit": 4}})


# what an orbax merge wrote: the same record as a safetensors merge's (the fields mean the same)
OrbaxMergeResult = MergeResult


def _tree_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def write_orbax_merged(candidates: Sequence[str | os.PathLike[str] | OrbaxCheckpoint], alpha: Sequence[float],
                       target: Path, *, workers: int | None = None, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                       accumulate: str = "float64") -> OrbaxMergeResult:
    """Write the linear merge of openpi step folders into the existing empty folder `target` (not atomic by
    itself: `run_merge` / `merge_orbax_checkpoints` wrap it): `target/params/` (orbax), `target/assets/` with
    every `norm_stats.json` mixed, and `merge_result.json`. `train_state/` is not copied."""
    if accumulate != "float64":
        raise ValueError(f"accumulate: openpi JAX checkpoints are merged in float64 (got {accumulate!r})")
    t0 = time.perf_counter()
    ckpts = open_orbax_candidates(candidates)
    a = normalize_weights(alpha, len(ckpts)).tolist()
    ocp = import_orbax()
    import jax  # optional extra chi0[jax]: tree utilities for orbax's save arguments

    workers = max(1, workers if workers is not None else (os.cpu_count() or 1))
    ref = ckpts[0]
    out_chunk_bytes, cache_bytes = _plan_chunks(ref, len(ckpts), chunk_bytes, workers)
    context = _read_context(cache_bytes)
    counts = {"mixed": 0, "copied": 0}

    def lazy(leaf: LeafInfo) -> LazyMix:
        stores = [ck.store(next(x for x in ck.leaves if x.key == leaf.key), context) for ck in ckpts]
        counts["mixed" if is_mixed(leaf.dtype) else "copied"] += 1

        def compute(box: tuple[slice, ...]) -> np.ndarray:
            # one candidate at a time: decoding all at once measured no faster here and raised peak RSS
            parts = [s[box].read().result() if box else s.read().result() for s in stores]
            return np.ascontiguousarray(mix_or_copy(parts, a, leaf.dtype, lambda: f"params {leaf.key!r} in "
                                                    f"{ref.params_dir} and the other candidates"))

        return LazyMix(leaf, compute)

    by_key = {leaf.keypath: lazy(leaf) for leaf in ref.leaves}

    def rebuild(tree: Any, prefix: tuple[str, ...] = ()) -> Any:
        if isinstance(tree, dict):
            return {k: rebuild(v, (*prefix, str(k))) for k, v in tree.items()}
        if isinstance(tree, list | tuple):
            return type(tree)(rebuild(v, (*prefix, str(i))) for i, v in enumerate(tree))
        return by_key[prefix]

    item = rebuild(ref.tree)
    abort = _Abort()
    total = sum(leaf.nbytes for leaf in ref.leaves)
    with progress(total=total, desc="merge", unit="B", unit_scale=True) as bar:
        lock = threading.Lock()

        def on_bytes(n: int) -> None:
            with lock:
                bar.update(n)

        handler = _streaming_handler(workers, abort, on_bytes)
        registry = ocp.type_handlers.create_type_handler_registry((LazyMix, handler))  # every leaf is a LazyMix
        save_args = jax.tree.map(lambda x: ocp.SaveArgs(chunk_byte_size=out_chunk_bytes[x.leaf.key]), item,
                                 is_leaf=lambda x: isinstance(x, LazyMix))
        checkpointer = ocp.Checkpointer(ocp.PyTreeCheckpointHandler(type_handler_registry=registry))
        try:
            checkpointer.save(target / PARAMS_DIR, args=ocp.args.PyTreeSave(item, save_args=save_args))
        except BaseException:
            abort.stop_and_wait()  # no chunk may still be writing when the caller deletes the folder
            raise
        finally:
            handler.pool.shutdown(wait=True, cancel_futures=True)
            with contextlib.suppress(Exception):
                checkpointer.close()
    result = OrbaxMergeResult(out=target, format=FORMAT, method="linear", alpha=a, workers=workers,
                              mixed_tensors=counts["mixed"], copied_tensors=counts["copied"])
    if (ref.path / ASSETS_DIR).is_dir():
        shutil.copytree(ref.path / ASSETS_DIR, target / ASSETS_DIR)
        result.copied_files.append(ASSETS_DIR)
        result.mixed_files = mix_assets([ck.path for ck in ckpts], a, target)
    write_result(target / MERGE_RESULT_FILE, "merge.checkpoint", {
        "candidates": [str(ck.path) for ck in ckpts], "alpha": a, "method": "linear", "format": FORMAT,
        "accumulate": accumulate, "mixed_arrays": counts["mixed"], "copied_arrays": counts["copied"],
        "mixed_files": result.mixed_files, "not_copied": [TRAIN_STATE_DIR]})
    result.files = [PARAMS_DIR, *([ASSETS_DIR] if result.copied_files else []), MERGE_RESULT_FILE]
    result.num_tensors = counts["mixed"] + counts["copied"]
    result.bytes_written = _tree_size(target / PARAMS_DIR)
    for ck in ckpts:
        ck.close()
    result.seconds = time.perf_counter() - t0
    return result


def merge_orbax_checkpoints(candidates: Sequence[str | os.PathLike[str]], weights: Sequence[float],
                            out: str | os.PathLike[str], *, workers: int | None = None,
                            chunk_bytes: int = DEFAULT_CHUNK_BYTES, overwrite: bool = False) -> OrbaxMergeResult:
    """Merge openpi step folders with `weights` into the step folder `out`, atomically: a failed or
    interrupted merge leaves nothing at `out` (an existing `out` untouched)."""
    refuse_output_over_inputs(out, candidates)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        result = write_orbax_merged(candidates, weights, tmp, workers=workers, chunk_bytes=chunk_bytes)
    result.out = Path(out)
    return result


# ---------------------------------------------------------------------------------------------------
# Whole trees in memory: the α search (every mix is scored many times) and the naive baseline.


def restore_params(ck: OrbaxCheckpoint) -> dict[str, np.ndarray]:
    """Every array of `ck` as numpy (own dtype), keyed by `LeafInfo.key` — restored by orbax itself."""
    ocp = import_orbax()
    import jax  # optional extra chi0[jax]: tree utilities for orbax's restore arguments

    # numpy leaves asked for explicitly: no device placement, and no sharding to guess from the saving topology
    args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), ck.tree)
    with ocp.PyTreeCheckpointer() as ckptr:
        tree = ckptr.restore(ck.params_dir, args=ocp.args.PyTreeRestore(item=ck.tree, restore_args=args))
    flat = dict(_flatten(tree))
    return {leaf.key: np.asarray(flat[leaf.keypath]) for leaf in ck.leaves}


def unflatten(ck: OrbaxCheckpoint, arrays: dict[str, Any]) -> dict[str, Any]:
    """The nested params tree of `ck`'s structure with `arrays` (keyed by `LeafInfo.key`) at the leaves."""
    out: dict[str, Any] = {}
    for leaf in ck.leaves:
        node = out
        for k in leaf.keypath[:-1]:
            node = node.setdefault(k, {})
        node[leaf.keypath[-1]] = arrays[leaf.key]
    return out


def save_params(path: Path, tree: dict[str, Any]) -> None:
    """Save a nested params tree with orbax's standard PyTree checkpointer (the naive merge; the tests)."""
    ocp = import_orbax()
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(path, tree)


def merge_orbax_naive(candidates: Sequence[str | os.PathLike[str]], weights: Sequence[float],
                      out: str | os.PathLike[str]) -> Path:
    """Restore every candidate fully, mix in memory, save with orbax (what a simple script does). Baseline only."""
    ckpts = open_orbax_candidates(candidates)
    a = normalize_weights(weights, len(ckpts)).tolist()
    trees = [restore_params(ck) for ck in ckpts]
    merged = {leaf.key: mix_or_copy([t[leaf.key] for t in trees], a, leaf.dtype, lambda: "naive merge")
              for leaf in ckpts[0].leaves}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_params(out / PARAMS_DIR, unflatten(ckpts[0], merged))
    return out
