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
import collections
import contextlib
import itertools
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chi0.arithmetic.array_mix import is_mixed, mix_or_copy
from chi0.arithmetic.result import MergeResult, normalize_weights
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
# The streaming writer: orbax writes the checkpoint, our handler fills each array chunk by chunk.


class LazyMix:
    """A leaf orbax is asked to save: the shape and dtype of an output array; `_MixPipeline` computes it."""

    def __init__(self, leaf: LeafInfo, whole: bool) -> None:
        self.leaf, self.whole = leaf, whole  # whole: computed as one piece (each input chunk decoded once)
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
    """Shared by the handler's pieces: stop at the next piece once the merge fails or is interrupted, and let
    the caller wait until no piece is in flight before it deletes the temporary folder."""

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


class _BoundedReads:
    """Run tensorstore reads `limit` at a time, the next one started as one finishes (from tensorstore's
    callback). Each job is (start, dst): `start()` gives a tensorstore future; `futures[i]` gives `dst` once
    the read has filled it, or the future's own array where `dst` is None. (A class, not closures calling
    themselves: such a cycle kept every read's array alive until the garbage collector ran.)"""

    def __init__(self, jobs: Sequence[tuple[Callable[[], Any], np.ndarray | None]], limit: int) -> None:
        self.futures: list[Future] = [Future() for _ in jobs]
        self._queue = collections.deque(enumerate(jobs))
        self._lock = threading.Lock()
        for _ in range(max(1, limit)):
            self._launch()

    def _launch(self) -> None:
        with self._lock:
            if not self._queue:
                return
            i, (start, dst) = self._queue.popleft()
        try:
            start().add_done_callback(lambda f: self._done(i, dst, f))
        except BaseException as exc:
            self.futures[i].set_exception(exc)
            self._launch()

    def _done(self, i: int, dst: np.ndarray | None, f: Any) -> None:
        try:
            got = f.result()
            self.futures[i].set_result(got if dst is None else dst)
        except BaseException as exc:
            self.futures[i].set_exception(exc)
        self._launch()


class _MixPipeline:
    """Computes every piece of the merged tree in a thread of its own, overlapped: while piece k is mixed
    (split across `workers` threads), tensorstore is already decoding the candidates' boxes of piece k+1
    (`workers` candidates at a time, into two reused banks of buffers) and encoding and writing piece k-1
    (several output chunks at once). The old design (each worker read, mixed and wrote one chunk at a time)
    left a core idle whenever both workers were waiting on a write, and at the tail. Memory stays bounded:
    the two banks (the piece being mixed, the one being read) and at most `ahead` mixed pieces that orbax's
    writes have not finished with.

    Orbax opens every output array concurrently; each of its writes `register`s the boxes of its array
    (known only once orbax has chosen the output chunks) and waits for their pieces. The pipeline takes the
    arrays in the order they were registered."""

    POLL_S = 0.1  # how often a waiting pipeline looks at the abort flag

    def __init__(self, leaves: Sequence[LeafInfo], stores: dict[str, list[Any]], alpha: Sequence[float],
                 where: Callable[[LeafInfo], str], workers: int, abort: _Abort, ahead: int = 2) -> None:
        self.leaves, self.stores, self.alpha, self.where = list(leaves), stores, list(alpha), where
        self.workers, self.abort = workers, abort
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="merge")
        self.slots = threading.Semaphore(ahead)
        # what each array's write registered, until the pipeline takes it; the pieces taken and not yet
        # delivered. Nothing here holds a delivered piece: its memory goes as soon as its write is done.
        self._registered: collections.deque[tuple[LeafInfo, list[tuple[tuple[slice, ...], Future]]]] = (
            collections.deque())
        self._arrived = threading.Semaphore(0)
        self._current: collections.deque[tuple[tuple[slice, ...], Future]] = collections.deque()
        self._taken: set[Future] = set()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="merge-pipeline", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def register(self, leaf: LeafInfo, boxes: list[tuple[slice, ...]]) -> list[Future]:
        """The futures of `leaf`'s pieces, one per box (called by orbax's write of that array)."""
        pieces: list[Future] = [Future() for _ in boxes]
        with self._lock:
            self._registered.append((leaf, list(zip(boxes, pieces))))
        self._arrived.release()
        return pieces

    def written(self) -> None:
        """One mixed piece is written: its memory is free for the next."""
        self.slots.release()

    def close(self) -> None:
        self.abort.event.set()
        self._thread.join(timeout=60)
        self.pool.shutdown(wait=True, cancel_futures=True)

    def _wait(self, ready: Callable[[float], bool]) -> None:
        while not ready(self.POLL_S):
            if self.abort.event.is_set():
                raise RuntimeError("merge interrupted")

    def _units(self) -> Iterator[tuple[LeafInfo, tuple[slice, ...], Future]]:
        for _ in self.leaves:  # in the order orbax's writes ask (one that never asks cannot block the others)
            self._wait(lambda t: self._arrived.acquire(timeout=t))
            with self._lock:
                leaf, pairs = self._registered.popleft()
                self._current = collections.deque(pairs)
            while self._current:
                with self._lock:
                    box, piece = self._current.popleft()
                    self._taken.add(piece)
                yield leaf, box, piece

    def _fail(self, exc: BaseException) -> None:
        """Every write still waiting for a piece hears of `exc` (orbax raises the first)."""
        with self._lock:
            waiting = [*self._taken, *(p for _, p in self._current),
                       *(p for _, pairs in self._registered for _, p in pairs)]
        for p in waiting:
            if not p.done():
                p.set_exception(exc)

    def _read(self, unit: tuple[LeafInfo, tuple[slice, ...], Future] | None, bank: list[np.ndarray]
              ) -> list[Future]:
        """Start decoding `unit`'s box of every candidate into the reused buffers of `bank`, `workers` at a
        time (each read holds tensorstore's own compressed and decoded copies of its chunk while it runs, so
        fewer at once bound that memory; two cores decode no faster with more). The futures give the arrays.

        Reused buffers on purpose: on this kind of machine a fresh 4 KB page costs ~4 µs to fault in, and
        reading the 4 benchmark candidates into new arrays cost ~25 % more CPU than into reused ones."""
        import tensorstore as ts  # optional extra chi0[jax]

        if unit is None:
            return []
        leaf, box, _ = unit
        shape = tuple(b.stop - b.start for b in box) if box else leaf.shape
        nbytes = int(np.prod(shape, dtype=np.int64)) * leaf.dtype.itemsize
        jobs = []
        for i, s in enumerate(self.stores[leaf.key]):
            src = s[box] if box else s
            if nbytes == 0:
                jobs.append((src.read, None))
                continue
            if i == len(bank):
                bank.append(np.empty(0, np.uint8))
            if bank[i].size < nbytes:
                bank[i] = np.empty(nbytes, np.uint8)
            dst = bank[i][:nbytes].view(leaf.dtype).reshape(shape)
            jobs.append((lambda src=src, dst=dst: ts.array(dst, copy=False, write=True).write(src), dst))
        return _BoundedReads(jobs, self.workers).futures

    def _run(self) -> None:
        banks: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])  # piece k is read into bank k % 2
        try:
            units = self._units()
            unit = next(units, None)
            reads = self._read(unit, banks[0])
            k = 0
            while unit is not None:
                leaf, _, piece = unit
                self.abort.enter()
                try:
                    parts = [r.result() for r in reads]
                    unit = next(units, None)
                    k += 1
                    reads = self._read(unit, banks[k % 2])  # the next piece decodes while this one is mixed
                    self._wait(lambda t: self.slots.acquire(timeout=t))
                    out = mix_or_copy(parts, self.alpha, leaf.dtype, lambda leaf=leaf: self.where(leaf),
                                      pool=self.pool, pieces=self.workers)
                    if not is_mixed(leaf.dtype):
                        out = np.array(out)  # a copy: the bank is overwritten by the piece after next
                    del parts
                    piece.set_result(np.ascontiguousarray(out))
                    with self._lock:
                        self._taken.discard(piece)
                    del out, piece
                finally:
                    self.abort.leave()
        except BaseException as exc:
            self._fail(exc)


def _streaming_handler(pipeline: _MixPipeline, abort: _Abort, on_bytes: Callable[[int], None]) -> Any:
    """A `NumpyHandler` whose writes take each array's pieces from `pipeline` (`LazyMix`: no array is held)."""
    import tensorstore as ts  # optional extra chi0[jax]
    from orbax.checkpoint import type_handlers

    class StreamingHandler(type_handlers.NumpyHandler):
        def __init__(self) -> None:
            try:
                super().__init__(deepcopy_host_arrays=False)  # a LazyMix holds no data to copy
            except TypeError:  # orbax < 0.12 has no such option (and copies nothing)
                super().__init__()

        def typestr(self) -> str:
            return "np.ndarray"  # what orbax records, so the standard handlers restore the leaf

        async def _open_and_write(self, value: Any, tspec: dict[str, Any], ts_context: Any) -> None:
            if not isinstance(value, LazyMix):
                return await super()._open_and_write(value, tspec, ts_context)
            t = await ts.open(ts.Spec(tspec), create=True, open=True, context=ts_context)
            full = tuple(slice(0, s) for s in value.shape)
            chunk = tuple(t.chunk_layout.write_chunk.shape or value.shape)
            boxes = [full] if value.whole else list(chunk_boxes(value.shape, chunk))
            pieces: list[Future | None] = list(pipeline.register(value.leaf, boxes))

            async def one(i: int) -> None:
                data = await asyncio.wrap_future(pieces[i])
                pieces[i] = None  # the piece's memory goes with its write, not with the whole array's
                abort.enter()
                try:
                    # the piece is never changed after: tensorstore may encode straight from it (no copy)
                    await t[boxes[i]].write(data, can_reference_source_data_indefinitely=True)
                    on_bytes(data.nbytes)
                finally:
                    abort.leave()
                    pipeline.written()

            await asyncio.gather(*(one(i) for i in range(len(boxes))))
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


def _plan_chunks(ck: OrbaxCheckpoint, n: int, chunk_bytes: int, workers: int) -> tuple[set[str], int]:
    """(the arrays computed as one piece, read cache bytes).

    An array stored as one chunk of at most `WHOLE_ARRAY_BYTES` (what orbax writes from one device) is
    computed as one piece, so each candidate's chunk is decoded once; it is still written in output chunks of
    `chunk_bytes`, which tensorstore encodes in parallel (one 64 MB zstd chunk is one thread's work) and which
    cost less to encode and to decode than one large chunk. Larger or sharded arrays are computed output chunk
    by output chunk, read through a cache that holds the decoded input chunks of every candidate for the
    pieces being read and mixed (capped at `MAX_CACHE_BYTES`: beyond it an input chunk is decoded again per
    output chunk, slower but within memory)."""
    chunks = _input_chunks(ck)
    whole, cached = set(), 0
    for leaf in ck.leaves:
        if chunks[leaf.key] == leaf.shape and leaf.nbytes <= max(chunk_bytes, WHOLE_ARRAY_BYTES):
            whole.add(leaf.key)
        else:
            chunk = int(np.prod(chunks[leaf.key], dtype=np.int64)) * leaf.dtype.itemsize
            cached = max(cached, chunk)
    cache = min(MAX_CACHE_BYTES, max(16 << 20, cached * n * (workers + 1)))
    return whole, cache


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
    whole, cache_bytes = _plan_chunks(ref, len(ckpts), chunk_bytes, workers)
    context = _read_context(cache_bytes)
    counts = {"mixed": 0, "copied": 0}
    stores = {}
    for leaf in ref.leaves:
        stores[leaf.key] = [ck.store(next(x for x in ck.leaves if x.key == leaf.key), context) for ck in ckpts]
        counts["mixed" if is_mixed(leaf.dtype) else "copied"] += 1
    by_key = {leaf.keypath: LazyMix(leaf, leaf.key in whole) for leaf in ref.leaves}

    def rebuild(tree: Any, prefix: tuple[str, ...] = ()) -> Any:
        if isinstance(tree, dict):
            return {k: rebuild(v, (*prefix, str(k))) for k, v in tree.items()}
        if isinstance(tree, list | tuple):
            return type(tree)(rebuild(v, (*prefix, str(i))) for i, v in enumerate(tree))
        return by_key[prefix]

    item = rebuild(ref.tree)
    abort = _Abort()
    pipeline = _MixPipeline(ref.leaves, stores, a, lambda leaf: f"params {leaf.key!r} in {ref.params_dir} and the "
                            "other candidates", workers, abort)
    total = sum(leaf.nbytes for leaf in ref.leaves)
    with progress(total=total, desc="merge", unit="B", unit_scale=True) as bar:
        lock = threading.Lock()

        def on_bytes(n: int) -> None:
            with lock:
                bar.update(n)

        handler = _streaming_handler(pipeline, abort, on_bytes)
        registry = ocp.type_handlers.create_type_handler_registry((LazyMix, handler))  # every leaf is a LazyMix
        save_args = jax.tree.map(lambda x: ocp.SaveArgs(chunk_byte_size=int(chunk_bytes)), item,
                                 is_leaf=lambda x: isinstance(x, LazyMix))
        checkpointer = ocp.Checkpointer(ocp.PyTreeCheckpointHandler(type_handler_registry=registry))
        pipeline.start()
        try:
            checkpointer.save(target / PARAMS_DIR, args=ocp.args.PyTreeSave(item, save_args=save_args))
        except BaseException:
            abort.stop_and_wait()  # no piece may still be writing when the caller deletes the folder
            raise
        finally:
            pipeline.close()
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
