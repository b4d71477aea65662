"""Write LeRobot v3.0 datasets: `DatasetWriter` (made by chi0.data.create; v2.1: chi0.data.v21, its subclass).

The layout and schemas are LeRobot 0.4's (see chi0.data.format): many episodes per data parquet file
(one row group per episode) and per mp4, rolling to a new file when a size limit is reached and to a
new chunk every `chunks_size` files. Everything is built in a hidden temporary sibling folder and
renamed into place by `finalize()` (chi0.utils.atomic_dir), so an interrupted write never leaves a
half dataset under the final name; appending builds a new copy (existing files hard-linked, never
modified) and swaps it in the same way.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from chi0.data.dataset import Dataset
from chi0.data.format import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_CHUNKS_SIZE,
    DEFAULT_DATA_FILE_SIZE_MB,
    DEFAULT_FEATURES,
    DEFAULT_VIDEO_FILE_SIZE_MB,
    EPISODES_PATH,
    STAT_NAMES,
    VIDEO_PATH,
    data_schema,
    encode_png,
    is_video,
    is_visual,
    normalize_features,
    to_arrow,
    video_info,
)
from chi0.data.stats import Stats, aggregate_stats, downsample_image, feature_stats, stats_to_json
from chi0.data.video import PacketCopier, VideoFileWriter, codec_name, stream_signature
from chi0.utils import atomic_dir, get_logger

log = get_logger(__name__)

RESERVED_EPISODE_COLUMNS = ("episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index")
KNOWN_EPISODE_COLUMNS = RESERVED_EPISODE_COLUMNS


def _next_location(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    file += 1
    if file >= chunks_size:
        return chunk + 1, 0
    return chunk, file


def _stats_columns(stats: Stats, features: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Flatten one episode's stats into LeRobot's `stats/<feature>/<stat>` columns (nested lists)."""
    out: dict[str, Any] = {}
    for name in features:
        if features[name]["dtype"] == "string" or name not in stats:
            continue
        for stat in STAT_NAMES:
            out[f"stats/{name}/{stat}"] = np.asarray(stats[name][stat]).tolist()
    return out


def _write_episode_files(new: pa.Table, path: Path, episodes_dir: Path) -> None:
    """Write the new episodes' metadata file at `path`, giving it and every existing `meta/episodes` file
    one schema: LeRobot loads them as one `datasets` table and refuses files whose columns differ (e.g.
    appended sped-up copies carry `time_scale_factor`, the originals `sim_initial_qpos`). Missing columns
    are null; an existing file is rewritten (as a new file, never through its hard link) only when its
    schema changes."""
    old = {p: pq.read_table(p) for p in sorted(episodes_dir.rglob("*.parquet")) if p != path}
    tables = {**old, path: new}
    schema = pa.unify_schemas([t.schema.remove_metadata() for t in tables.values()], promote_options="permissive")
    for p, table in tables.items():
        if p in old and table.schema.remove_metadata().equals(schema):
            continue
        cols = [table.column(f.name).cast(f.type) if f.name in table.column_names else pa.nulls(len(table), f.type)
                for f in schema]
        tmp = p.with_name(f".{p.name}.tmp")  # a fresh file: `p` may be a hard link into the appended dataset
        pq.write_table(pa.Table.from_arrays(cols, schema=schema), tmp, compression="snappy")
        os.replace(tmp, p)


def _stats_arrow_type(name: str, stat: str, spec: dict[str, Any]) -> pa.DataType:
    if stat == "count":
        return pa.list_(pa.int64())
    integer = spec["dtype"].startswith(("int", "uint")) or spec["dtype"] == "bool"
    leaf = pa.int64() if (stat in ("min", "max") and integer and not is_visual(spec)) else pa.float64()
    if is_visual(spec):
        return pa.list_(pa.list_(pa.list_(leaf)))
    typ: pa.DataType = pa.list_(leaf)
    for _ in range(len(spec["shape"]) - 1):
        typ = pa.list_(typ)
    return typ


class DatasetWriter:
    """Collects frames episode by episode and writes a LeRobot v3.0 dataset at `root` on `finalize()`.

    `chi0.data.v21.DatasetWriterV21` writes the v2.1 layout through the same frame/episode API; the
    `_make_schema`, `_stat_image` and `_visual_stats` hooks are where the two layouts differ below the API.
    """

    codebase_version = CODEBASE_VERSION
    stat_names: tuple[str, ...] = STAT_NAMES

    def __init__(self, root: str | os.PathLike[str], fps: int, features: dict[str, dict[str, Any]], *,
                 robot_type: str | None = None, video_codec: str = "av1", chunks_size: int = DEFAULT_CHUNKS_SIZE,
                 data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_MB,
                 video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_MB, overwrite: bool = False,
                 _append_from: Any = None) -> None:
        self.root = Path(root)
        self.fps = int(fps)
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.robot_type = robot_type
        self.video_codec = codec_name(video_codec)
        self.chunks_size = int(chunks_size)
        self.data_files_size_in_mb = data_files_size_in_mb
        self.video_files_size_in_mb = video_files_size_in_mb
        user = normalize_features(features)
        for spec in user.values():
            if is_video(spec):
                h, w, _ = spec["shape"]
                spec["info"] = video_info(h, w, self.fps, self.video_codec)
        self.features: dict[str, dict[str, Any]] = {**user, **{k: dict(v) for k, v in DEFAULT_FEATURES.items()}}
        self.video_keys = [k for k, v in self.features.items() if is_video(v)]
        self.image_keys = [k for k, v in self.features.items() if v["dtype"] == "image"]
        self._user_keys = list(user)
        self._schema = self._make_schema()

        self._ctx = atomic_dir(self.root, overwrite=overwrite or _append_from is not None)
        self._tmp = self._ctx.__enter__()
        self._closed = False
        # state carried over from an existing dataset when appending
        self._tasks: dict[str, int] = {}
        self._episode_rows: list[dict[str, Any]] = []  # new episodes' metadata rows
        self._episode_stats: list[Stats] = []  # stats of ALL episodes (old + new), for meta/stats.json
        self._num_old_episodes = 0
        self._num_frames = 0
        self._data_loc = (0, 0)
        self._video_loc = {k: (0, 0) for k in self.video_keys}
        self._meta_loc = (0, 0)
        if _append_from is not None:
            self._init_append(_append_from)
            self._user_keys = [k for k in self.features if k not in DEFAULT_FEATURES]
            self._schema = self._make_schema()

        self._data_writer: pq.ParquetWriter | None = None
        self._data_bytes = 0
        self._videos: dict[str, PacketCopier] = {}  # the shared mp4 per camera that episodes are appended to
        self._episode_video: dict[str, VideoFileWriter] = {}  # the current episode, encoded on its own
        self._video_time: dict[str, float] = {}
        self._video_sig: dict[str, Any] = {}
        self._reset_episode()

    # ------------------------------------------------------------------ hooks
    def _make_schema(self) -> pa.Schema:
        return data_schema(self.features)

    def _stat_image(self, img: np.ndarray) -> np.ndarray:
        """What is kept of each frame of a camera for its episode statistics (a small strided copy)."""
        return downsample_image(img).copy()

    def _visual_stats(self, images: list[np.ndarray], n: int) -> dict[str, np.ndarray]:
        """One camera's episode statistics from the kept frames (`_stat_image`) of its `n` frames."""
        stats = feature_stats(np.stack(images), visual=True)
        stats["count"] = np.array([n], dtype=np.int64)
        return stats

    # ------------------------------------------------------------------ append
    def _adopt(self, ds: Any, rewritten: set[Path]) -> None:
        """Start from dataset `ds` (either layout): its features must match ours; every file that stays
        as it is is hard-linked (appending only adds files), those in `rewritten` are written fresh."""
        assert isinstance(ds, Dataset)
        old_user = {k: v for k, v in ds.features.items() if k not in DEFAULT_FEATURES}
        mine = {k: v for k, v in self.features.items() if k not in DEFAULT_FEATURES}
        for k in set(old_user) | set(mine):
            a, b = old_user.get(k), mine.get(k)
            if a is None or b is None or a["dtype"] != b["dtype"] or list(a["shape"]) != list(b["shape"]):
                raise ValueError(f"{ds.root}: cannot append, feature {k!r} differs ({a} vs {b})")
        self.features = {k: dict(v) for k, v in ds.features.items()}  # keep the existing info (codec etc.)
        for src in ds.root.rglob("*"):
            rel = src.relative_to(ds.root)
            if src.is_dir() or rel in rewritten:
                continue
            dst = self._tmp / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src, dst)
            except OSError:
                shutil.copy2(src, dst)
        self._tasks = {t: i for i, t in enumerate(ds.tasks)}
        self._num_old_episodes = ds.num_episodes
        self._num_frames = ds.num_frames

    def _init_append(self, ds: Any) -> None:
        self._adopt(ds, {Path("meta/info.json"), Path("meta/stats.json"), Path("meta/tasks.parquet")})
        for k in self.video_keys:
            self.features[k].setdefault("info", {})
        self._episode_stats = [ds.episode_stats(e) for e in range(ds.num_episodes)]
        last = ds.episode_info(ds.num_episodes - 1) if ds.num_episodes else {}
        cs = self.chunks_size
        self._data_loc = _next_location(int(last.get("data/chunk_index", 0)), int(last.get("data/file_index", -1)), cs)
        for k in self.video_keys:
            self._video_loc[k] = _next_location(int(last.get(f"videos/{k}/chunk_index", 0)),
                                                int(last.get(f"videos/{k}/file_index", -1)), cs)
        self._meta_loc = _next_location(int(last.get("meta/episodes/chunk_index", 0)),
                                        int(last.get("meta/episodes/file_index", -1)), cs)

    # ------------------------------------------------------------------ frames
    def _reset_episode(self) -> None:
        self._buf: dict[str, list[Any]] = {k: [] for k in self._user_keys if not is_video(self.features[k])}
        self._buf_task: list[str] = []
        self._buf_ts: list[float] = []
        self._stat_imgs: dict[str, list[np.ndarray]] = {k: [] for k in self._user_keys if is_visual(self.features[k])}
        self._n = 0

    @property
    def num_episodes(self) -> int:
        return self._num_old_episodes + len(self._episode_rows)

    def add_frame(self, frame: dict[str, Any]) -> None:
        """Add one frame of the current episode: every declared feature plus `task` (str)."""
        if self._closed:
            raise ValueError(f"{self.root}: writer already finalized")
        task = frame.get("task")
        if not isinstance(task, str) or not task:
            raise ValueError(f"{self.root}: frame {self._n} needs a non-empty 'task' string, got {task!r}")
        unknown = [k for k in frame if k not in self.features and k != "task"]
        if unknown:
            raise KeyError(f"{self.root}: frame {self._n} has undeclared keys {unknown} (features: {self._user_keys})")
        missing = [k for k in self._user_keys if k not in frame]
        if missing:
            raise KeyError(f"{self.root}: frame {self._n} lacks features {missing}")
        if self._n == 0:
            for k in self.video_keys:
                self._episode_video[k] = self._episode_encoder(k)
        for k in self._user_keys:
            spec = self.features[k]
            value = frame[k]
            if is_visual(spec):
                img = np.asarray(value)
                if img.dtype != np.uint8 or list(img.shape) != list(spec["shape"]):
                    raise ValueError(f"{self.root}: frame {self._n}, {k!r}: expected uint8 HWC {spec['shape']}, "
                                     f"got {img.dtype} {list(img.shape)}")
                self._stat_imgs[k].append(self._stat_image(img))
                if is_video(spec):
                    self._episode_video[k].add(img)
                else:
                    self._buf[k].append(encode_png(img))
                continue
            if spec["dtype"] == "string":
                self._buf[k].append(str(value))
                continue
            arr = np.asarray(value, dtype=np.dtype(spec["dtype"]))
            shape = list(spec["shape"])
            if list(arr.shape) != shape and not (shape == [1] and arr.ndim == 0):
                raise ValueError(f"{self.root}: frame {self._n}, {k!r}: expected shape {shape}, got {list(arr.shape)}")
            self._buf[k].append(arr.reshape(shape))
        self._buf_task.append(task)
        ts = frame.get("timestamp")
        self._buf_ts.append(float(ts) if ts is not None else self._n / self.fps)
        self._n += 1

    def _episode_encoder(self, key: str) -> VideoFileWriter:
        """Each episode is encoded into a temporary mp4 of its own (exact size, starts on a keyframe) and
        then appended packet by packet to the shared file, as LeRobot encodes per episode and concatenates."""
        h, w, _ = self.features[key]["shape"]
        path = self._tmp / ".episode" / f"{key}.mp4"
        return VideoFileWriter(path, self.fps, h, w, self.video_codec)

    def save_episode(self, info: dict[str, Any] | None = None) -> int:
        """Write the buffered frames as one episode; `info` adds per-episode metadata columns. Returns its index."""
        if self._closed:
            raise ValueError(f"{self.root}: writer already finalized")
        n = self._n
        if n == 0:
            raise ValueError(f"{self.root}: save_episode() with no frames (call add_frame first)")
        cols: dict[str, Any] = {k: (v if self.features[k]["dtype"] in ("image", "string") else np.stack(v))
                                for k, v in self._buf.items()}
        cols["timestamp"] = np.asarray(self._buf_ts, dtype=np.float32)
        cols["frame_index"] = np.arange(n, dtype=np.int64)
        visual = {}
        for k, imgs in self._stat_imgs.items():
            visual[k] = self._visual_stats(imgs, n)
        for k in self.video_keys:
            enc = self._episode_video.pop(k)
            enc.close()
            self._append_video(k, enc.path, 0.0, n, self.fps)
            enc.path.unlink()
        ep = self._commit_episode(cols, list(self._buf_task), visual, info)
        self._reset_episode()
        return ep

    def add_episode_from(self, src: Any, e: int, *, columns: dict[str, np.ndarray] | None = None,
                         task_fn: Any = None, info: dict[str, Any] | None = None) -> int:
        """Copy episode `e` of Dataset `src` (any readable version) without re-encoding its images or videos.

        `columns` adds or replaces per-frame columns ([T, ...] arrays for declared features); `task_fn(task,
        episode_index, frame_index) -> str` rewrites task strings; the source's extra episode info is kept.
        Video packets are copied when the episode starts on a keyframe, else its frames are re-encoded.
        """
        if self._closed:
            raise ValueError(f"{self.root}: writer already finalized")
        if self._n:
            raise ValueError(f"{self.root}: {self._n} frames added but not saved before copying an episode")
        n = src.episode_lengths[e]
        arrs = src.episode(e)
        cols: dict[str, Any] = {}
        for k in self._user_keys:
            spec = self.features[k]
            if columns is not None and k in columns:
                value = np.asarray(columns[k])
                want = [n] if list(spec["shape"]) == [1] else [n, *spec["shape"]]
                if list(value.shape) != want and not (list(spec["shape"]) == [1] and list(value.shape) == [n, 1]):
                    raise ValueError(f"{self.root}: column {k!r} for episode {e} has shape {list(value.shape)}, "
                                     f"expected {want}")
                cols[k] = value.reshape(want).astype(np.dtype(spec["dtype"])) if spec["dtype"] != "string" else value
            elif spec["dtype"] == "image":
                g0 = int(src.episode_from_index[e])
                cols[k] = [src.image_bytes(k, g0 + t) for t in range(n)]
            elif is_video(spec):
                continue
            elif k in arrs:
                cols[k] = arrs[k]
            else:
                raise KeyError(f"{src.root}: episode {e} has no column {k!r} and none was given")
        cols["timestamp"] = np.asarray(arrs["timestamp"], dtype=np.float32)
        cols["frame_index"] = np.asarray(arrs["frame_index"], dtype=np.int64)
        tasks = [src.tasks[int(i)] for i in arrs["task_index"]]
        if task_fn is not None:
            tasks = [str(task_fn(t, int(e), int(fi))) for t, fi in zip(tasks, cols["frame_index"], strict=True)]
        src_stats = src.episode_stats(e)
        visual: Stats = {}
        for k in self._user_keys:
            spec = self.features[k]
            if not is_visual(spec):
                continue
            if is_video(spec):
                self._copy_video(k, src, e, n)
            if k in src_stats and all(stat in src_stats[k] for stat in self.stat_names):
                visual[k] = {s: np.asarray(src_stats[k][s]) for s in self.stat_names}
            else:
                g0 = int(src.episode_from_index[e])
                imgs = (src.video_frames(k, e) if is_video(spec) else np.stack([src.image(k, g0 + t) for t in range(n)]))
                visual[k] = self._visual_stats([self._stat_image(x) for x in imgs], n)
        extra = {k: v for k, v in src.episode_info(e).items() if k not in KNOWN_EPISODE_COLUMNS
                 and not k.startswith(("videos/", "data/", "meta/", "stats/"))}
        extra.update(info or {})
        return self._commit_episode(cols, tasks, visual, extra)

    def _copy_video(self, key: str, src: Any, e: int, n: int) -> None:
        path, start = src.video_location(key, e)
        try:
            self._append_video(key, path, start, n, src.fps)
            return
        except ValueError as exc:
            if "keyframe" not in str(exc):
                raise
            log.warning("%s; re-encoding episode %d of %s", exc, e, key)
        enc = self._episode_encoder(key)  # fall back: decode and re-encode this episode
        for img in src.video_frames(key, e):
            enc.add(img)
        enc.close()
        self._append_video(key, enc.path, 0.0, n, self.fps)
        enc.path.unlink()

    def _append_video(self, key: str, path: Path, start: float, n: int, fps: float) -> None:
        """Append frames [start, start + n/fps) of mp4 `path` to the camera's shared file, without re-encoding.
        Streams with other codec parameters (extradata) start a new file, since one mp4 has one stream header."""
        sig = stream_signature(path)
        if key in self._videos and self._video_sig.get(key) != sig:
            self._roll_video(key)
        sink = self._videos.get(key)
        if sink is None:
            chunk, file = self._video_loc[key]
            out = self._tmp / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            sink = PacketCopier(out, path)
            self._videos[key] = sink
            self._video_time[key] = 0.0
            self._video_sig[key] = sig
        sink.copy_span(path, start, n, fps)

    def _roll_video(self, key: str) -> None:
        sink = self._videos.pop(key, None)
        if sink is not None:
            sink.close()
        self._video_loc[key] = _next_location(*self._video_loc[key], self.chunks_size)

    def _index_episode(self, cols: dict[str, Any], tasks: list[str], info: dict[str, Any] | None
                       ) -> tuple[int, int, dict[str, Any]]:
        """The episode's frame count, number and checked info; fills its episode/index/task_index columns
        (the part of committing an episode that every LeRobot version shares)."""
        n = len(tasks)
        info = dict(info or {})
        clash = [k for k in info if k in RESERVED_EPISODE_COLUMNS or k.startswith(("stats/", "videos/", "data/", "meta/"))]
        if clash:
            raise ValueError(f"{self.root}: episode info keys {clash} clash with LeRobot's episode columns")
        ep = self.num_episodes
        for t in tasks:
            self._tasks.setdefault(t, len(self._tasks))
        cols["episode_index"] = np.full(n, ep, dtype=np.int64)
        cols["index"] = np.arange(self._num_frames, self._num_frames + n, dtype=np.int64)
        cols["task_index"] = np.asarray([self._tasks[t] for t in tasks], dtype=np.int64)
        return n, ep, info

    def _commit_episode(self, cols: dict[str, Any], tasks: list[str], visual_stats: Stats,
                        info: dict[str, Any] | None) -> int:
        n, ep, info = self._index_episode(cols, tasks, info)
        table = pa.Table.from_arrays(
            [to_arrow(self.features[f.name], cols[f.name]) for f in self._schema], schema=self._schema)

        # per-episode stats, in feature order
        stats: Stats = {}
        for k, spec in self.features.items():
            if spec["dtype"] == "string":
                continue
            stats[k] = visual_stats[k] if is_visual(spec) else feature_stats(np.asarray(cols[k]))

        if self._data_writer is None:
            chunk, file = self._data_loc
            path = self._tmp / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(path, self._schema, compression="snappy")
            self._data_bytes = 0
        self._data_writer.write_table(table, row_group_size=max(n, 1))
        row: dict[str, Any] = {
            "episode_index": ep,
            "tasks": list(dict.fromkeys(tasks)),
            "length": n,
            "data/chunk_index": self._data_loc[0],
            "data/file_index": self._data_loc[1],
            "dataset_from_index": self._num_frames,
            "dataset_to_index": self._num_frames + n,
        }
        self._data_bytes += table.nbytes
        if self._data_bytes >= self.data_files_size_in_mb * 1024 * 1024:
            self._data_writer.close()
            self._data_writer = None
            self._data_loc = _next_location(*self._data_loc, self.chunks_size)
        for k in self.video_keys:
            w = self._videos[k]
            start = self._video_time[k]
            end = start + n / self.fps
            row[f"videos/{k}/chunk_index"] = self._video_loc[k][0]
            row[f"videos/{k}/file_index"] = self._video_loc[k][1]
            row[f"videos/{k}/from_timestamp"] = start
            row[f"videos/{k}/to_timestamp"] = end
            self._video_time[k] = end
            if w.bytes_written >= self.video_files_size_in_mb * 1024 * 1024:
                self._roll_video(k)
        row.update(_stats_columns(stats, self.features))
        row["meta/episodes/chunk_index"] = self._meta_loc[0]
        row["meta/episodes/file_index"] = self._meta_loc[1]
        row.update(info)
        self._episode_rows.append(row)
        self._episode_stats.append(stats)
        self._num_frames += n
        return ep

    # ------------------------------------------------------------------ finish
    def _episodes_table(self) -> pa.Table:
        fields: list[pa.Field] = [
            pa.field("episode_index", pa.int64()), pa.field("tasks", pa.list_(pa.string())),
            pa.field("length", pa.int64()), pa.field("data/chunk_index", pa.int64()),
            pa.field("data/file_index", pa.int64()), pa.field("dataset_from_index", pa.int64()),
            pa.field("dataset_to_index", pa.int64()),
        ]
        for k in self.video_keys:
            fields += [pa.field(f"videos/{k}/chunk_index", pa.int64()), pa.field(f"videos/{k}/file_index", pa.int64()),
                       pa.field(f"videos/{k}/from_timestamp", pa.float64()),
                       pa.field(f"videos/{k}/to_timestamp", pa.float64())]
        for k, spec in self.features.items():
            if spec["dtype"] == "string":
                continue
            fields += [pa.field(f"stats/{k}/{s}", _stats_arrow_type(k, s, spec)) for s in STAT_NAMES]
        fields += [pa.field("meta/episodes/chunk_index", pa.int64()), pa.field("meta/episodes/file_index", pa.int64())]
        known = {f.name for f in fields}
        extra = [k for row in self._episode_rows for k in row if k not in known]
        names = [f.name for f in fields] + list(dict.fromkeys(extra))
        arrays = []
        for f in fields:
            arrays.append(pa.array([row.get(f.name) for row in self._episode_rows], type=f.type))
        for k in dict.fromkeys(extra):
            values = [row.get(k) for row in self._episode_rows]
            try:
                arrays.append(pa.array(values))
            except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
                raise ValueError(f"{self.root}: episode info {k!r} has values Arrow cannot store together ({exc})") \
                    from None
        return pa.Table.from_arrays(arrays, names=names)

    def _tasks_table(self) -> pa.Table:
        tasks = sorted(self._tasks, key=self._tasks.get)
        pandas_meta = {
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "str",
                                "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None},
                {"name": None, "field_name": "__index_level_0__", "pandas_type": "object", "numpy_type": "str",
                 "metadata": None},
            ],
            "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
        }
        schema = pa.schema([pa.field("task_index", pa.int64()), pa.field("__index_level_0__", pa.large_string())],
                           metadata={b"pandas": json.dumps(pandas_meta).encode()})
        return pa.Table.from_arrays([pa.array([self._tasks[t] for t in tasks], pa.int64()),
                                     pa.array(tasks, pa.large_string())], schema=schema)

    def _info(self) -> dict[str, Any]:
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": self.num_episodes,
            "total_frames": self._num_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_files_size_in_mb,
            "video_files_size_in_mb": self.video_files_size_in_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{self.num_episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_keys else None,
            "features": self.features,
        }

    def _write_meta(self) -> None:
        """meta/ of the v3.0 layout: episodes, tasks, stats and info."""
        meta = self._tmp / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        if self._episode_rows:
            path = self._tmp / EPISODES_PATH.format(chunk_index=self._meta_loc[0], file_index=self._meta_loc[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            _write_episode_files(self._episodes_table(), path, meta / "episodes")
        pq.write_table(self._tasks_table(), meta / "tasks.parquet", compression="snappy")
        stats = aggregate_stats(self._episode_stats)
        (meta / "stats.json").write_text(json.dumps(stats_to_json(stats), indent=4))
        (meta / "info.json").write_text(json.dumps(self._info(), indent=4))

    _LAYOUT = ""
    """How `finalize` names the layout in its log line (the v2.1 writer: " (v2.1)")."""

    def finalize(self) -> Path:
        """Close all files, write meta/ (`_write_meta`: the layout's own) and move the dataset into place."""
        if self._closed:
            return self.root
        if self._n:
            raise ValueError(f"{self.root}: {self._n} frames were added but not saved (call save_episode first)")
        if self.num_episodes == 0:
            self.abort()
            raise ValueError(f"{self.root}: no episodes were saved; nothing written")
        try:
            if self._data_writer is not None:
                self._data_writer.close()
                self._data_writer = None
            for w in self._videos.values():
                w.close()
            self._videos.clear()
            shutil.rmtree(self._tmp / ".episode", ignore_errors=True)
            self._write_meta()
        except BaseException as exc:
            self._closed = True
            self._ctx.__exit__(type(exc), exc, exc.__traceback__)
            raise
        self._closed = True
        self._ctx.__exit__(None, None, None)
        log.info("wrote %s%s: %d episodes, %d frames", self.root, self._LAYOUT, self.num_episodes, self._num_frames)
        return self.root

    def abort(self) -> None:
        """Discard everything written so far; the final path is left as it was."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            if self._data_writer is not None:
                self._data_writer.close()
        for w in [*self._videos.values(), *self._episode_video.values()]:
            with contextlib.suppress(Exception):
                w.close()
        err = RuntimeError("aborted")
        with contextlib.suppress(RuntimeError):
            self._ctx.__exit__(RuntimeError, err, None)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.finalize()
        else:
            self.abort()

    def __del__(self) -> None:  # a writer dropped without finalize leaves no temp folder behind
        with contextlib.suppress(Exception):
            if not self._closed:
                self.abort()
