"""Write LeRobot v2.1 datasets, laid out and summarised as LeRobot 0.3.3 (the last v2.1 release) does.

openpi and the χ0 reference release pin a LeRobot of the v2.1 era, so a dataset that chi0 labels,
mirrors or speeds up for them has to come back as v2.1. The layout differs from v3.0 in every file:

* one parquet file per episode, `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`
  (`episode_chunk = episode_index // chunks_size`), with `datasets` 3.x feature types (`Sequence`);
* one mp4 per camera per episode, `videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`,
  each starting at t = 0 (a copied v2.1 episode's mp4 is copied byte for byte);
* `meta/episodes.jsonl`, `meta/tasks.jsonl` and `meta/episodes_stats.jsonl` (min, max, mean, std and count
  per feature and episode, no quantiles) and no `meta/stats.json`.

The statistics are computed the way LeRobot 0.3.3's `compute_episode_stats` computes them (numpy in the
column's own dtype; cameras from an evenly spaced sample of at most 100 frames, strided down above
300 pixels, channel-first, on the 0..1 scale), so an episode copied through chi0 keeps exactly the
statistics LeRobot wrote for it. `DatasetWriterV21` has `DatasetWriter`'s API (add_frame /
save_episode / add_episode_from / finalize) and the same atomic folder handling.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from chi0.data.format import arrow_type, is_video, is_visual, to_arrow
from chi0.data.stats import Stats
from chi0.data.video import PacketCopier, count_frames
from chi0.data.writer import DatasetWriter
from chi0.utils import get_logger

log = get_logger(__name__)

V21 = "v2.1"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V21_STAT_NAMES = ("min", "max", "mean", "std", "count")
V21_META_FILES = ("meta/info.json", "meta/episodes.jsonl", "meta/tasks.jsonl", "meta/episodes_stats.jsonl")

# LeRobot 0.3.3 `compute_stats`: sample_indices / auto_downsample_height_width.
_MIN_SAMPLES, _MAX_SAMPLES, _SAMPLE_POWER = 100, 10_000, 0.75
_DOWNSAMPLE_TARGET, _DOWNSAMPLE_THRESHOLD = 150, 300


def sample_indices(length: int) -> np.ndarray:
    """The frames LeRobot 0.3.3 samples from an episode of `length` for image statistics."""
    low = min(_MIN_SAMPLES, length)
    num = max(low, min(int(length ** _SAMPLE_POWER), _MAX_SAMPLES))
    return np.round(np.linspace(0, length - 1, num)).astype(int)


def stat_image(image: np.ndarray) -> np.ndarray:
    """A uint8 HWC frame as LeRobot 0.3.3 keeps it for statistics: channel-first, strided above 300 px."""
    chw = np.ascontiguousarray(np.asarray(image, dtype=np.uint8).transpose(2, 0, 1))
    _, h, w = chw.shape
    if max(h, w) < _DOWNSAMPLE_THRESHOLD:
        return chw
    step = int(w / _DOWNSAMPLE_TARGET) if w > h else int(h / _DOWNSAMPLE_TARGET)
    return np.ascontiguousarray(chw[:, ::step, ::step])


def visual_stats(frames: list[np.ndarray] | np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel (C,1,1) stats on the 0..1 scale of one episode's frames (already `stat_image`d, all of
    them: the sample is drawn here); `count` is the number of sampled frames, as LeRobot 0.3.3 stores it."""
    sampled = np.stack([frames[int(i)] for i in sample_indices(len(frames))])
    raw = {"min": np.min(sampled, axis=(0, 2, 3), keepdims=True), "max": np.max(sampled, axis=(0, 2, 3), keepdims=True),
           "mean": np.mean(sampled, axis=(0, 2, 3), keepdims=True), "std": np.std(sampled, axis=(0, 2, 3), keepdims=True)}
    out = {k: np.squeeze(v / 255.0, axis=0) for k, v in raw.items()}
    out["count"] = np.array([len(sampled)])
    return {k: out[k] for k in V21_STAT_NAMES}


def numeric_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """min/max/mean/std/count over frames in the column's own dtype, as LeRobot 0.3.3 computes them."""
    arr = np.asarray(values)
    keep = arr.ndim == 1
    return {"min": np.min(arr, axis=0, keepdims=keep), "max": np.max(arr, axis=0, keepdims=keep),
            "mean": np.mean(arr, axis=0, keepdims=keep), "std": np.std(arr, axis=0, keepdims=keep),
            "count": np.array([len(arr)])}


def stat_timestamps(timestamps: np.ndarray, frame_index: np.ndarray, fps: int) -> np.ndarray:
    """The float64 timestamps LeRobot computed its statistics from: it keeps `frame_index / fps` in float64
    and stores float32, so a stored value equal to that cast stands for the float64 one."""
    stored = np.asarray(timestamps)
    if stored.dtype == np.float64:
        return stored
    ideal = np.asarray(frame_index, dtype=np.float64) / float(fps)
    return np.where(ideal.astype(stored.dtype) == stored, ideal, stored.astype(np.float64))


def _jsonable(stats: Stats) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def _json_line(obj: Any) -> str:
    """One line as the `jsonlines` package writes it for LeRobot (json.dumps, non-ASCII kept)."""
    return json.dumps(obj, ensure_ascii=False)


def _hf_feature(spec: dict[str, Any]) -> dict[str, Any]:
    """The `datasets` 3.x feature description (LeRobot 0.3.3 pins datasets<4, which has `Sequence`, not `List`)."""
    if spec["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": spec["dtype"], "_type": "Value"}
    shape = list(spec["shape"])
    return value if shape == [1] else {"feature": value, "length": shape[0], "_type": "Sequence"}


def _arrow_v21(spec: dict[str, Any]) -> pa.DataType:
    if spec["dtype"] == "image" or list(spec["shape"]) == [1]:
        return arrow_type(spec)
    scalar = arrow_type({"dtype": spec["dtype"], "shape": [1]})
    return pa.list_(pa.field("element", scalar), int(spec["shape"][0]))


def v21_schema(features: dict[str, dict[str, Any]]) -> pa.Schema:
    """Arrow schema of a v2.1 episode parquet file, with the `huggingface` metadata `datasets` 3.x writes."""
    for name, spec in features.items():
        if not is_visual(spec) and len(spec["shape"]) > 1:
            raise ValueError(f"feature {name!r}: shape {list(spec['shape'])}: the v2.1 writer stores scalars and "
                             "vectors (LeRobot 0.3.3 keeps higher ranks as datasets ArrayND extension types)")
    stored = {k: v for k, v in features.items() if not is_video(v)}
    meta = json.dumps({"info": {"features": {k: _hf_feature(v) for k, v in stored.items()}}})
    return pa.schema([pa.field(k, _arrow_v21(v)) for k, v in stored.items()], metadata={b"huggingface": meta.encode()})


class DatasetWriterV21(DatasetWriter):
    """A `DatasetWriter` that writes (or appends to) a LeRobot v2.1 dataset."""

    codebase_version = V21
    stat_names = V21_STAT_NAMES

    def __init__(self, root: str | os.PathLike[str], fps: int, features: dict[str, dict[str, Any]], **kwargs: Any):
        self._v21_episodes: list[str] = []  # meta/episodes.jsonl lines, old and new
        self._v21_stats: list[str] = []  # meta/episodes_stats.jsonl lines, old and new
        super().__init__(root, fps, features, **kwargs)

    # ------------------------------------------------------------------ hooks
    def _make_schema(self) -> pa.Schema:
        return v21_schema(self.features)

    def _stat_image(self, img: np.ndarray) -> np.ndarray:
        return stat_image(img)

    def _visual_stats(self, images: list[np.ndarray], n: int) -> dict[str, np.ndarray]:
        return visual_stats(images)

    def _episode_path(self, template: str, episode: int, **keys: Any) -> Path:
        return self._tmp / template.format(episode_chunk=episode // self.chunks_size, episode_index=episode, **keys)

    # ------------------------------------------------------------------ append
    def _init_append(self, ds: Any) -> None:
        # rewritten here; a meta/stats.json of another writer would be stale (LeRobot 0.3.3 ignores it in v2.1)
        self._adopt(ds, {Path(p) for p in (*V21_META_FILES, "meta/stats.json")})
        meta = ds.root / "meta"
        self._v21_episodes = [ln for ln in (meta / "episodes.jsonl").read_text(encoding="utf-8").splitlines()
                              if ln.strip()]
        stats = meta / "episodes_stats.jsonl"
        self._v21_stats = [ln for ln in stats.read_text(encoding="utf-8").splitlines() if ln.strip()] \
            if stats.is_file() else []

    # ------------------------------------------------------------------ episodes
    def _append_video(self, key: str, path: Path, start: float, n: int, fps: float) -> None:
        """Episode `self.num_episodes`'s mp4 for camera `key`: frames [start, start + n/fps) of `path`,
        the file itself when it is exactly that episode (LeRobot's bytes stay as they are)."""
        out = self._episode_path(V21_VIDEO_PATH, self.num_episodes, video_key=key)
        out.parent.mkdir(parents=True, exist_ok=True)
        if start == 0.0 and count_frames(path) == n:
            shutil.copyfile(path, out)
            return
        sink = PacketCopier(out, path)
        try:
            sink.copy_span(path, start, n, fps)
        finally:
            sink.close()

    def _commit_episode(self, cols: dict[str, Any], tasks: list[str], visual_stats: Stats,
                        info: dict[str, Any] | None) -> int:
        n, ep, info = self._index_episode(cols, tasks, info)
        table = pa.Table.from_arrays([to_arrow(self.features[f.name], cols[f.name]).cast(f.type) for f in self._schema],
                                     schema=self._schema)
        path = self._episode_path(V21_DATA_PATH, ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, compression="snappy")

        stats: Stats = {}
        for k, spec in self.features.items():
            if spec["dtype"] == "string":
                continue
            if is_visual(spec):
                stats[k] = visual_stats[k]
            elif k == "timestamp":
                stats[k] = numeric_stats(stat_timestamps(cols[k], cols["frame_index"], self.fps))
            else:
                values = np.asarray(cols[k])
                stats[k] = numeric_stats(values.reshape(n) if list(spec["shape"]) == [1] else values)
        row = {"episode_index": ep, "tasks": list(dict.fromkeys(tasks)), "length": n}
        for k, v in info.items():
            row[k] = v.item() if isinstance(v, np.generic) else v.tolist() if isinstance(v, np.ndarray) else v
        try:
            self._v21_episodes.append(_json_line(row))
        except TypeError as exc:
            raise ValueError(f"{self.root}: episode info of episode {ep} is not JSON ({exc})") from None
        self._v21_stats.append(_json_line({"episode_index": ep, "stats": _jsonable(stats)}))
        self._episode_rows.append(row)
        self._episode_stats.append(stats)
        self._num_frames += n
        return ep

    # ------------------------------------------------------------------ finish
    def _info(self) -> dict[str, Any]:
        n = self.num_episodes
        return {
            "codebase_version": V21,
            "robot_type": self.robot_type,
            "total_episodes": n,
            "total_frames": self._num_frames,
            "total_tasks": len(self._tasks),
            "total_videos": n * len(self.video_keys),
            "total_chunks": -(-n // self.chunks_size),
            "chunks_size": self.chunks_size,
            "fps": self.fps,
            "splits": {"train": f"0:{n}"},
            "data_path": V21_DATA_PATH,
            "video_path": V21_VIDEO_PATH if self.video_keys else None,
            "features": self.features,
        }

    _LAYOUT = " (v2.1)"

    def _write_meta(self) -> None:
        """meta/ of the v2.1 layout: info.json and the three jsonl files (tasks, episodes, episode stats)."""
        meta = self._tmp / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        tasks = sorted(self._tasks, key=self._tasks.get)
        lines = {"tasks.jsonl": [_json_line({"task_index": self._tasks[t], "task": t}) for t in tasks],
                 "episodes.jsonl": self._v21_episodes, "episodes_stats.jsonl": self._v21_stats}
        for name, rows in lines.items():
            (meta / name).write_text("".join(f"{r}\n" for r in rows), encoding="utf-8")
        (meta / "info.json").write_text(json.dumps(self._info(), indent=4, ensure_ascii=False), encoding="utf-8")


__all__ = ["V21", "V21_DATA_PATH", "V21_STAT_NAMES", "V21_VIDEO_PATH", "DatasetWriterV21", "numeric_stats",
           "sample_indices", "stat_image", "v21_schema", "visual_stats"]
