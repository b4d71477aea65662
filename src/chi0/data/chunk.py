"""`ChunkDataset`: the torch Dataset training reads — an observation plus the next H actions.

Item semantics follow LeRobot's `delta_timestamps`: action rows t..t+H-1 and state rows t-n+1..t are
clamped into the frame's episode and the clamped positions flagged (`action_is_pad`,
`observation.state_is_pad`). Random access into video is the slow part, so decoded frames are cached
per (camera, episode): an episode is decoded once, sequentially, and kept in an LRU cache whose size
is bounded by `cache_mb`; episodes larger than the cache fall back to decoding single frames. For
datasets whose decoded frames exceed memory, `cache_dir` keeps them in a memmap on disk instead.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chi0.data.dataset import Dataset, EpisodeIndexError, open_dataset
from chi0.data.format import DEFAULT_FEATURES, is_scalar
from chi0.data.stats import Stats
from chi0.keys import ACTION_KEY, ENV_KEY, STATE_KEY
from chi0.utils.atomic import remove_stale_leftovers
from chi0.utils.images import image_to_tensor

SKIP_EXTRA = set(DEFAULT_FEATURES) | {STATE_KEY, ENV_KEY, ACTION_KEY}


class FrameCache:
    """LRU of decoded episode videos, bounded in bytes (uint8 [T, H, W, 3] per camera and episode)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self.bytes = 0
        self.hits = 0
        self.misses = 0

    def get(self, key: tuple[str, int]) -> np.ndarray | None:
        arr = self._items.get(key)
        if arr is not None:
            self._items.move_to_end(key)
            self.hits += 1
        else:
            self.misses += 1
        return arr

    def put(self, key: tuple[str, int], arr: np.ndarray) -> None:
        if arr.nbytes > self.max_bytes:
            return
        self._items[key] = arr
        self.bytes += arr.nbytes
        while self.bytes > self.max_bytes and self._items:
            _, old = self._items.popitem(last=False)
            self.bytes -= old.nbytes


def _create_zeroed(final: Path, shape: tuple[int, ...]) -> None:
    """A zero-filled uint8 .npy at `final`, never half-made: built as `.tmp-<name>.<pid>.npy` (a
    file the size of every decoded frame) and renamed; a killed run's one is removed by the next
    run (`remove_stale_leftovers`, which logs it) once its PID is gone."""
    tmp = final.with_name(f".tmp-{final.name}.{os.getpid()}.npy")
    try:
        np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape).flush()
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class DiskFrameCache:
    """Decoded frames in one uint8 memmap per camera ([num_frames, H, W, 3]) under `cache_dir`.

    For datasets whose decoded frames do not fit in memory: each episode is decoded once (by whichever
    DataLoader worker needs it first) and later reads are memmap slices, so process memory stays small
    (the OS page cache holds what fits). A per-camera `<key>.filled` byte per episode marks what is done.
    The folder name is a fingerprint of the dataset (path, frame count, info.json mtime).
    """

    def __init__(self, ds: Dataset, keys: Sequence[str], cache_dir: str | os.PathLike[str]) -> None:
        import hashlib

        stamp = f"{ds.root.resolve()}|{ds.num_frames}|{(ds.root / 'meta' / 'info.json').stat().st_mtime_ns}"
        self.dir = Path(cache_dir) / hashlib.sha256(stamp.encode()).hexdigest()[:16]
        self.dir.mkdir(parents=True, exist_ok=True)
        self._starts = ds.episode_from_index
        self._frames: dict[str, np.memmap] = {}
        self._filled: dict[str, np.memmap] = {}
        self.hits = self.misses = 0
        self.bytes = 0
        self.max_bytes = 0  # no process memory is held: the OS page cache backs the memmaps
        for key in keys:
            shape = (ds.num_frames, *ds.features[key]["shape"])
            data, flags = self.dir / f"{key}.u8", self.dir / f"{key}.filled"
            for path in (data, flags):  # what a run killed while creating these left (its PID is gone)
                remove_stale_leftovers(path)
            if not data.exists() or not flags.exists():
                _create_zeroed(data, shape)
                _create_zeroed(flags, (ds.num_episodes,))
            self._frames[key] = np.load(data, mmap_mode="r+")
            self._filled[key] = np.load(flags, mmap_mode="r+")
            if self._frames[key].shape != shape:
                raise ValueError(f"{data}: cached frames have shape {self._frames[key].shape}, expected {shape}")

    def get(self, item: tuple[str, int]) -> np.ndarray | None:
        key, e = item
        if key in self._filled and self._filled[key][e]:
            self.hits += 1
            return self._frames[key][self._starts[e]:self._starts[e + 1]]
        self.misses += 1
        return None

    def put(self, item: tuple[str, int], arr: np.ndarray) -> None:
        key, e = item
        self._frames[key][self._starts[e]:self._starts[e + 1]] = arr
        self._frames[key].flush()
        self._filled[key][e] = 1
        self._filled[key].flush()


class ChunkDataset(torch.utils.data.Dataset):
    """Frames of a LeRobot dataset as training items with an action chunk of `chunk_length`.

    Item (torch tensors): `observation.state` [S] (or [n_obs_steps, S] plus `observation.state_is_pad`),
    `observation.environment_state` likewise if the dataset has it, `observation.images.<cam>` float32
    [3, H, W] in [0, 1], `action` [H, A], `action_is_pad` bool [H], `task` (str), `task_index`,
    `episode_index`, `frame_index`, `index`, `timestamp`, and every other scalar per-frame column
    (e.g. `advantage_indicator`, `stage_index`). Values are not normalised.
    """

    def __init__(self, dataset_or_root: Dataset | str | os.PathLike[str], chunk_length: int = 50, *,
                 n_obs_steps: int = 1, camera_keys: Sequence[str] | None = None,
                 episodes: Sequence[int] | None = None, action_key: str = ACTION_KEY,
                 state_key: str = STATE_KEY, extra_keys: Sequence[str] | None = None,
                 cache_mb: float = 1024.0, cache_dir: str | os.PathLike[str] | None = None,
                 task_fn: Any = None) -> None:
        self.dataset = dataset_or_root if isinstance(dataset_or_root, Dataset) else open_dataset(dataset_or_root)
        ds = self.dataset
        if chunk_length < 1 or n_obs_steps < 1:
            raise ValueError(f"chunk_length and n_obs_steps must be >= 1, got {chunk_length}, {n_obs_steps}")
        self.chunk_length = int(chunk_length)
        self.n_obs_steps = int(n_obs_steps)
        cols = ds.columns()
        if action_key not in cols:
            raise KeyError(f"{ds.root}: no {action_key!r} feature (features: {list(ds.features)})")
        self.action_key = action_key
        self.state_keys = [k for k in (state_key, ENV_KEY) if k in cols]
        if camera_keys is None:
            self.camera_keys = list(ds.camera_keys)
        else:
            bad = [k for k in camera_keys if k not in ds.camera_keys]
            if bad:
                raise KeyError(f"{ds.root}: camera keys {bad} not in the dataset (cameras: {ds.camera_keys})")
            self.camera_keys = list(camera_keys)
        if extra_keys is None:
            extra_keys = [k for k, spec in ds.features.items()
                          if k not in SKIP_EXTRA and k in cols and is_scalar(spec) and spec["dtype"] != "string"]
        self.extra_keys = list(extra_keys)
        self.task_fn = task_fn
        eps = range(ds.num_episodes) if episodes is None else [int(e) for e in episodes]
        for e in eps:
            if not 0 <= e < ds.num_episodes:
                raise EpisodeIndexError(f"{ds.root}: episode {e} out of range (dataset has {ds.num_episodes})")
        self.episodes = list(eps)
        starts = ds.episode_from_index
        self._indices = np.concatenate(
            [np.arange(starts[e], starts[e + 1]) for e in self.episodes] or [np.zeros(0, np.int64)]).astype(np.int64)
        # per global frame: first and last global index of its episode
        lengths = np.diff(starts)
        self._ep_start = np.repeat(starts[:-1], lengths)
        self._ep_end = np.repeat(starts[1:] - 1, lengths)
        self._cols = cols
        self.cache: FrameCache | DiskFrameCache = (
            DiskFrameCache(ds, [k for k in self.camera_keys if k in ds.video_keys], cache_dir)
            if cache_dir is not None else FrameCache(int(cache_mb * 1024 * 1024)))
        self._pid = os.getpid()

    @property
    def stats(self) -> Stats:
        return self.dataset.stats

    @property
    def fps(self) -> int:
        return self.dataset.fps

    def __len__(self) -> int:
        return len(self._indices)

    def _camera_frame(self, key: str, g: int) -> np.ndarray:
        ds = self.dataset
        if key not in ds.video_keys:
            return ds.image(key, g)
        if self._pid != os.getpid() and isinstance(self.cache, FrameCache):  # new worker: its own memory cache
            self.cache = FrameCache(self.cache.max_bytes)
            self._pid = os.getpid()
        e, t = ds.locate(g)
        frames = self.cache.get((key, e))
        if frames is None:
            h, w, c = ds.features[key]["shape"]
            if isinstance(self.cache, FrameCache) and ds.episode_lengths[e] * h * w * c > self.cache.max_bytes:
                return ds.video_frames(key, e, [t])[0]
            frames = ds.video_frames(key, e)
            self.cache.put((key, e), frames)
        return frames[t]

    def get_batch(self, ks: Sequence[int]) -> dict[str, Any] | list[dict[str, Any]]:
        """A whole batch of items at once (see `BatchedChunks`).

        Without cameras the batch is gathered with a few vectorised numpy indexing ops (one per column)
        instead of building and collating a dict of ~12 tensors per item: at batch 64 that was ~800 small
        tensor copies a step, a fifth of a CPU training step. The result equals `collate_batch` of the
        items. With cameras it returns the items (decoding dominates there).
        """
        if self.camera_keys or self.task_fn is not None:
            return [self[int(k)] for k in ks]
        n = len(self)
        ks_arr = np.asarray(ks, dtype=np.int64)
        if ks_arr.size and (ks_arr.min() < -n or ks_arr.max() >= n):
            raise EpisodeIndexError(f"items {ks_arr.min()}..{ks_arr.max()} out of range (ChunkDataset has {n} items)")
        g = self._indices[ks_arr]
        start, end = self._ep_start[g], self._ep_end[g]
        batch: dict[str, Any] = {}
        for key in self.state_keys:
            arr = self._cols[key]
            if self.n_obs_steps == 1:
                batch[key] = torch.from_numpy(np.asarray(arr[g]))
            else:
                q = g[:, None] + np.arange(-self.n_obs_steps + 1, 1)[None]
                batch[key] = torch.from_numpy(arr[np.clip(q, start[:, None], end[:, None])])
                batch[f"{key}_is_pad"] = torch.from_numpy(q < start[:, None])
        q = g[:, None] + np.arange(self.chunk_length)[None]
        batch[self.action_key] = torch.from_numpy(self._cols[self.action_key][np.clip(q, start[:, None], end[:, None])])
        batch[f"{self.action_key}_is_pad"] = torch.from_numpy(q > end[:, None])
        for key in ("timestamp", "frame_index", "episode_index", "index", "task_index", *self.extra_keys):
            batch[key] = torch.from_numpy(np.asarray(self._cols[key])[g])
        tasks = self.dataset.tasks
        batch["task"] = [tasks[int(t)] for t in np.asarray(self._cols["task_index"])[g]]
        return batch

    def __getitem__(self, k: int) -> dict[str, Any]:
        if not -len(self) <= k < len(self):
            raise EpisodeIndexError(f"item {k} out of range (ChunkDataset has {len(self)} items)")
        g = int(self._indices[k])
        start, end = int(self._ep_start[g]), int(self._ep_end[g])
        item: dict[str, Any] = {}
        for key in self.state_keys:
            arr = self._cols[key]
            if self.n_obs_steps == 1:
                item[key] = torch.from_numpy(np.array(arr[g]))
            else:
                q = np.arange(g - self.n_obs_steps + 1, g + 1)
                item[key] = torch.from_numpy(arr[np.clip(q, start, end)])
                item[f"{key}_is_pad"] = torch.from_numpy(q < start)
        q = np.arange(g, g + self.chunk_length)
        item[self.action_key] = torch.from_numpy(self._cols[self.action_key][np.clip(q, start, end)])
        item[f"{self.action_key}_is_pad"] = torch.from_numpy(q > end)
        for key in self.camera_keys:
            img = self._camera_frame(key, g)
            item[key] = image_to_tensor(img)
        for key in ("timestamp", "frame_index", "episode_index", "index", "task_index", *self.extra_keys):
            item[key] = torch.as_tensor(np.array(self._cols[key][g]))
        task = self.dataset.tasks[int(self._cols["task_index"][g])]
        if self.task_fn is not None:
            task = self.task_fn(task, int(self._cols["episode_index"][g]), int(self._cols["frame_index"][g]))
        item["task"] = task
        return item


class BatchedChunks(torch.utils.data.Dataset):
    """A `ChunkDataset` that torch's DataLoader reads a batch at a time (`__getitems__`, which the loader
    calls with a batch's indices), gathered by `ChunkDataset.get_batch`; pair it with `collate_batch`.
    A wrapper rather than a method of `ChunkDataset`, so a plain DataLoader over a ChunkDataset keeps
    torch's per-item semantics."""

    def __init__(self, chunks: ChunkDataset) -> None:
        self.chunks = chunks

    def __len__(self) -> int:
        return len(self.chunks)

    def __getitem__(self, k: int) -> dict[str, Any]:
        return self.chunks[k]

    def __getitems__(self, ks: Sequence[int]) -> dict[str, Any] | list[dict[str, Any]]:
        return self.chunks.get_batch(ks)


def collate_batch(items: dict[str, Any] | list[dict[str, Any]]) -> dict[str, Any]:
    """DataLoader collate for `ChunkDataset`: a batch `__getitems__` already built passes through;
    a list of items is collated as torch's default collate does."""
    if isinstance(items, dict):
        return items
    return torch.utils.data.default_collate(items)
