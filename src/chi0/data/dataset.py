"""Read LeRobot datasets (v3.0 and v2.1) with pyarrow and PyAV: `open_dataset(root) -> Dataset`.

Opening reads only metadata and the (small) numeric columns of the data parquet files into memory;
images embedded in parquet and video frames are decoded on demand. Opening never writes anything,
so a dataset that fails to open is left exactly as it was.
"""

from __future__ import annotations

import json
import os
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from chi0.data.format import (
    DEFAULT_FEATURES,
    READABLE_VERSIONS,
    decode_image,
    from_arrow,
    is_video,
    is_visual,
)
from chi0.data.stats import Stats, aggregate_stats, stats_from_json
from chi0.data.video import VideoReader
from chi0.utils import recover_interrupted


class EpisodeIndexError(IndexError, ValueError):
    """An episode or frame index outside the dataset (also a ValueError so the CLI reports it in one line)."""


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    rows = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{n}: not valid JSON ({exc})") from None
    return rows


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        table = pq.read_table(path, columns=columns)
    except (pa.ArrowInvalid, OSError) as exc:
        raise ValueError(f"{path}: not a readable parquet file ({exc})") from None
    return table


def _require(info: dict[str, Any], key: str, where: Path) -> Any:
    if key not in info:
        raise KeyError(f"{where}: missing key {key!r}")
    return info[key]


class Dataset:
    """A LeRobot dataset opened read-only. Frames are addressed by global index 0..num_frames-1."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not self.root.is_dir() and not recover_interrupted(self.root):  # a killed overwrite's swap
            raise FileNotFoundError(f"{self.root}: dataset folder not found")
        self.info: dict[str, Any] = _read_json(info_path)
        if not isinstance(self.info, dict):
            raise ValueError(f"{info_path}: expected a JSON object (LeRobot info), got a JSON {type(self.info).__name__}")
        version = str(self.info.get("codebase_version", ""))
        if version not in READABLE_VERSIONS:
            raise ValueError(f"{info_path}: unknown codebase_version {version!r} (chi0 reads {', '.join(READABLE_VERSIONS)})")
        self.version = version
        self.fps = int(_require(self.info, "fps", info_path))
        feats = _require(self.info, "features", info_path)
        self.features: dict[str, dict[str, Any]] = {
            k: {**v, "shape": list(v["shape"])} for k, v in feats.items()
        }
        for name, spec in self.features.items():
            if "dtype" not in spec or "shape" not in spec:
                raise ValueError(f"{info_path}: feature {name!r} lacks 'dtype' or 'shape'")
        self.robot_type = self.info.get("robot_type")
        self.camera_keys = [k for k, v in self.features.items() if is_visual(v)]
        self.video_keys = [k for k in self.camera_keys if is_video(self.features[k])]
        self.image_keys = [k for k in self.camera_keys if not is_video(self.features[k])]
        self._videos = VideoReader()
        self._image_cache: dict[tuple[Path, str], pa.ChunkedArray] = {}
        if version == "v3.0":
            self._load_v30()
        else:
            self._load_v2()
        self._check_lengths()

    # ------------------------------------------------------------------ loading
    def _load_v30(self) -> None:
        meta = self.root / "meta"
        tasks_tab = _read_parquet(meta / "tasks.parquet")
        name_col = "task" if "task" in tasks_tab.column_names else "__index_level_0__"
        if name_col not in tasks_tab.column_names or "task_index" not in tasks_tab.column_names:
            raise KeyError(f"{meta / 'tasks.parquet'}: expected columns 'task_index' and the task string "
                           f"('__index_level_0__'), found {tasks_tab.column_names}")
        by_index = dict(zip(tasks_tab["task_index"].to_pylist(), tasks_tab[name_col].to_pylist(), strict=True))
        self.tasks: list[str] = [by_index[i] for i in sorted(by_index)]
        ep_files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files:
            raise FileNotFoundError(f"{meta / 'episodes'}: no chunk-*/file-*.parquet episode metadata files")
        tables = [_read_parquet(p) for p in ep_files]
        episodes = pa.concat_tables(tables, promote_options="permissive").to_pylist()
        episodes.sort(key=lambda r: int(r["episode_index"]))
        self._episodes = episodes
        for pos, row in enumerate(episodes):
            if int(row["episode_index"]) != pos:
                raise ValueError(f"{meta / 'episodes'}: episode indices must be 0..{len(episodes) - 1}, "
                                 f"found {row['episode_index']} at position {pos}")
        data_tpl = _require(self.info, "data_path", self.root / "meta" / "info.json")
        files: list[Path] = []
        for row in episodes:
            p = self.root / data_tpl.format(chunk_index=int(row["data/chunk_index"]),
                                            file_index=int(row["data/file_index"]))
            if p not in files:
                files.append(p)
        self._data_files = files
        self._load_columns(files)
        stats_path = meta / "stats.json"
        self._stats_json = _read_json(stats_path) if stats_path.is_file() else None

    def _load_v2(self) -> None:
        meta = self.root / "meta"
        tasks = _read_jsonl(meta / "tasks.jsonl")
        by_index = {int(r["task_index"]): r["task"] for r in tasks}
        self.tasks = [by_index[i] for i in sorted(by_index)]
        episodes = _read_jsonl(meta / "episodes.jsonl")
        episodes.sort(key=lambda r: int(r["episode_index"]))
        for pos, row in enumerate(episodes):
            if int(row["episode_index"]) != pos:
                raise ValueError(f"{meta / 'episodes.jsonl'}: episode indices must be 0..{len(episodes) - 1}, "
                                 f"found {row['episode_index']} at position {pos}")
        chunks_size = int(self.info.get("chunks_size", 1000))
        data_tpl = _require(self.info, "data_path", meta / "info.json")
        files = [self.root / data_tpl.format(episode_chunk=e // chunks_size, episode_index=e)
                 for e in range(len(episodes))]
        self._episodes = episodes
        self._data_files = files
        self._load_columns(files)
        self._episode_stats_v2: dict[int, Stats] = {}
        stats_path = meta / "episodes_stats.jsonl"
        if stats_path.is_file():
            for r in _read_jsonl(stats_path):
                self._episode_stats_v2[int(r["episode_index"])] = stats_from_json(r["stats"])
        # LeRobot 0.3.3 reads a v2.1 dataset's stats from episodes_stats.jsonl and ignores a meta/stats.json
        # left beside it (v2.0 has only stats.json); so does chi0, so both see the same numbers
        has_episode_stats = self.version != "v2.0" and stats_path.is_file()
        self._stats_json = None if has_episode_stats or not (meta / "stats.json").is_file() \
            else _read_json(meta / "stats.json")

    def _load_columns(self, files: list[Path]) -> None:
        """Read every non-image column of the data files into memory, ordered by (episode, frame)."""
        stored = [k for k, v in self.features.items() if not is_visual(v)]
        parts: dict[str, list[np.ndarray]] = {k: [] for k in stored}
        self._row_file: list[tuple[Path, int]] = []  # per file: (path, number of rows)
        for path in files:
            if not path.is_file():
                raise FileNotFoundError(f"{path}: data file not found (listed by the episode metadata)")
            schema = pq.read_schema(path)
            missing = [k for k in stored if k not in schema.names]
            if missing:
                raise KeyError(f"{path}: columns {missing} declared in meta/info.json are missing "
                               f"(file has {schema.names})")
            for k in self.image_keys:
                if k not in schema.names:
                    raise KeyError(f"{path}: image column {k!r} declared in meta/info.json is missing")
            table = _read_parquet(path, columns=stored)
            for k in stored:
                parts[k].append(from_arrow(k, self.features[k], table[k], str(path)))
            self._row_file.append((path, table.num_rows))
        cols = {k: (np.concatenate(v) if v else np.zeros((0,))) for k, v in parts.items()}
        ep = cols["episode_index"].astype(np.int64)
        fi = cols["frame_index"].astype(np.int64)
        order = np.lexsort((fi, ep))
        self._file_row = np.concatenate([np.stack([np.full(n, i), np.arange(n)], 1)
                                         for i, (_, n) in enumerate(self._row_file)])[order]
        self._cols = {k: v[order] for k, v in cols.items()}

    def _check_lengths(self) -> None:
        ep_col = self._cols["episode_index"]
        counts = np.bincount(ep_col, minlength=len(self._episodes)) if len(ep_col) else np.zeros(len(self._episodes))
        self.episode_lengths: list[int] = [int(r["length"]) for r in self._episodes]
        if len(counts) > len(self._episodes):
            raise ValueError(f"{self.root}: data holds episode {len(counts) - 1}, the metadata lists only "
                             f"{len(self._episodes)} episodes")
        for e, (want, got) in enumerate(zip(self.episode_lengths, counts, strict=True)):
            if int(got) != want:
                raise ValueError(f"{self._data_files[0] if self.version == 'v3.0' else self._data_files[e]}: "
                                 f"episode {e} has {int(got)} frames in the data, its metadata says length {want}")
        self._from = np.concatenate([[0], np.cumsum(self.episode_lengths)]).astype(np.int64)
        self.num_episodes = len(self._episodes)
        self.num_frames = int(self._from[-1])
        total = self.info.get("total_frames")
        if total is not None and int(total) != self.num_frames:
            raise ValueError(f"{self.root / 'meta' / 'info.json'}: total_frames = {total}, the data holds "
                             f"{self.num_frames} frames")

    # ------------------------------------------------------------------ metadata
    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (f"Dataset({str(self.root)!r}, version={self.version}, fps={self.fps}, episodes={self.num_episodes}, "
                f"frames={self.num_frames}, cameras={self.camera_keys})")

    @property
    def episode_from_index(self) -> np.ndarray:
        """Global index of each episode's first frame (plus the total at the end)."""
        return self._from

    def _check_episode(self, e: int) -> int:
        e = int(e)
        if not 0 <= e < self.num_episodes:
            raise EpisodeIndexError(f"{self.root}: episode index {e} out of range (dataset has {self.num_episodes})")
        return e

    def _check_frame(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < self.num_frames:
            raise EpisodeIndexError(f"{self.root}: frame index {i} out of range (dataset has {self.num_frames})")
        return i

    def locate(self, i: int) -> tuple[int, int]:
        """(episode, frame within episode) of global frame `i`."""
        i = self._check_frame(i)
        e = int(np.searchsorted(self._from, i, side="right") - 1)
        return e, i - int(self._from[e])

    def episode_info(self, e: int) -> dict[str, Any]:
        """The episode's metadata row (tasks, length, file locations, extra fields), without stats."""
        row = self._episodes[self._check_episode(e)]
        return {k: v for k, v in row.items() if not k.startswith("stats/")}

    def episode_stats(self, e: int) -> Stats:
        e = self._check_episode(e)
        if self.version != "v3.0":
            return self._episode_stats_v2.get(e, {})
        out: Stats = {}
        for k, v in self._episodes[e].items():
            if k.startswith("stats/") and v is not None:
                _, feat, stat = k.split("/")
                feat = k[len("stats/"):-(len(stat) + 1)]
                out.setdefault(feat, {})[stat] = np.asarray(v)
        return out

    @cached_property
    def stats(self) -> Stats:
        """meta/stats.json, or (v2.1) the aggregate of meta/episodes_stats.jsonl, as LeRobot 0.3.3 reads it."""
        if self._stats_json is not None:
            return stats_from_json(self._stats_json)
        return aggregate_stats(self.episode_stats(e) for e in range(self.num_episodes))

    # ------------------------------------------------------------------ data access
    def columns(self) -> dict[str, np.ndarray]:
        """Every non-visual column over all frames (read-only views), ordered by global index."""
        return self._cols

    def episode(self, e: int) -> dict[str, np.ndarray]:
        """Whole-episode arrays of every non-visual feature: [T, ...] ([T] for shape-[1] features)."""
        e = self._check_episode(e)
        a, b = int(self._from[e]), int(self._from[e + 1])
        return {k: v[a:b] for k, v in self._cols.items()}

    def frame(self, i: int) -> dict[str, Any]:
        """One frame: numpy values (scalars for shape-[1] features), images uint8 HWC, `task` string."""
        i = self._check_frame(i)
        out: dict[str, Any] = {k: v[i] for k, v in self._cols.items()}
        for k in self.camera_keys:
            out[k] = self.image(k, i)
        out["task"] = self.tasks[int(out["task_index"])]
        return out

    def task_of(self, i: int) -> str:
        return self.tasks[int(self._cols["task_index"][self._check_frame(i)])]

    def image(self, key: str, i: int) -> np.ndarray:
        """uint8 HWC image of camera `key` at global frame `i`."""
        if key not in self.camera_keys:
            raise KeyError(f"{self.root}: {key!r} is not an image/video feature (cameras: {self.camera_keys})")
        i = self._check_frame(i)
        if key in self.video_keys:
            e, t = self.locate(i)
            return self.video_frames(key, e, [t])[0]
        fi, row = self._file_row[i]
        path = self._row_file[int(fi)][0]
        return decode_image(self.image_bytes(key, i), f"{path} ({key}, row {int(row)})")

    def image_bytes(self, key: str, i: int) -> bytes:
        """The encoded (PNG) bytes of image feature `key` at global frame `i`, as stored in the parquet."""
        if key not in self.image_keys:
            raise KeyError(f"{self.root}: {key!r} is not an image feature stored in parquet (images: {self.image_keys})")
        fi, row = self._file_row[self._check_frame(i)]
        path = self._row_file[int(fi)][0]
        col = self._image_cache.get((path, key))
        if col is None:
            col = _read_parquet(path, columns=[key])[key]
            # keep one file's image columns in memory (frames are mostly read in order)
            self._image_cache = {k: v for k, v in self._image_cache.items() if k[0] == path}
            self._image_cache[(path, key)] = col
        value = col[int(row)].as_py()
        data = value.get("bytes") if isinstance(value, dict) else None
        if data is None:
            img_path = value.get("path") if isinstance(value, dict) else None
            if img_path and (self.root / img_path).is_file():
                return (self.root / img_path).read_bytes()
            raise ValueError(f"{path}: image {key!r} of row {int(row)} has no bytes")
        return data

    def video_location(self, key: str, e: int) -> tuple[Path, float]:
        """(mp4 path, start time of episode `e` in it in seconds) for video feature `key`."""
        e = self._check_episode(e)
        if key not in self.video_keys:
            raise KeyError(f"{self.root}: {key!r} is not a video feature (videos: {self.video_keys})")
        tpl = self.info.get("video_path")
        if not tpl:
            raise KeyError(f"{self.root / 'meta' / 'info.json'}: video feature {key!r} but no 'video_path'")
        if self.version == "v3.0":
            row = self._episodes[e]
            prefix = f"videos/{key}/"
            try:
                chunk, file = int(row[prefix + "chunk_index"]), int(row[prefix + "file_index"])
                start = float(row[prefix + "from_timestamp"])
            except (KeyError, TypeError):
                raise KeyError(f"{self.root / 'meta' / 'episodes'}: episode {e} lacks {prefix}chunk_index/"
                               "file_index/from_timestamp") from None
            return self.root / tpl.format(video_key=key, chunk_index=chunk, file_index=file), start
        chunks_size = int(self.info.get("chunks_size", 1000))
        return self.root / tpl.format(episode_chunk=e // chunks_size, video_key=key, episode_index=e), 0.0

    def video_frames(self, key: str, e: int, frame_indices: list[int] | np.ndarray | None = None) -> np.ndarray:
        """uint8 [N, H, W, 3] frames `frame_indices` (default: all) of episode `e` of camera `key`."""
        e = self._check_episode(e)
        length = self.episode_lengths[e]
        t = np.arange(length) if frame_indices is None else np.asarray(frame_indices, dtype=np.int64)
        if t.size and (t.min() < 0 or t.max() >= length):
            raise EpisodeIndexError(f"{self.root}: frame {int(t.max())} out of range for episode {e} (length {length})")
        path, start = self.video_location(key, e)
        frames = self._videos.read(path, start + t / self.fps, self.fps)
        want = tuple(self.features[key]["shape"])
        if frames.shape[1:] != want:
            raise ValueError(f"{path}: frames are {frames.shape[1:]}, meta/info.json says {key} has shape {want}")
        return frames

    def close(self) -> None:
        self._videos.close()


def open_dataset(root: str | os.PathLike[str]) -> Dataset:
    """Open a LeRobot dataset (v3.0 or v2.1, detected from meta/info.json) read-only."""
    return Dataset(root)


__all__ = ["DEFAULT_FEATURES", "Dataset", "EpisodeIndexError", "open_dataset"]
