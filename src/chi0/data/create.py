"""`create_dataset` / `append_dataset`: the writer of the version asked for (v3.0: chi0.data.writer, v2.1:
chi0.data.v21, which subclasses it). Here, not in writer.py, so that neither writer module imports the other's
subclass."""

from __future__ import annotations

import os
from typing import Any

from chi0.data.dataset import open_dataset
from chi0.data.format import (
    CODEBASE_VERSION,
    DEFAULT_CHUNKS_SIZE,
    DEFAULT_DATA_FILE_SIZE_MB,
    DEFAULT_FEATURES,
    DEFAULT_VIDEO_FILE_SIZE_MB,
    WRITABLE_VERSIONS,
    check_writable,
)
from chi0.data.v21 import DatasetWriterV21
from chi0.data.writer import DatasetWriter


def _writer_class(codebase_version: str) -> type[DatasetWriter]:
    version = check_writable(codebase_version)
    if version == CODEBASE_VERSION:
        return DatasetWriter
    return DatasetWriterV21


def create_dataset(root: str | os.PathLike[str], fps: int, features: dict[str, dict[str, Any]],
                   robot_type: str | None = None, video_codec: str = "av1", *,
                   codebase_version: str = CODEBASE_VERSION, **kwargs: Any) -> DatasetWriter:
    """Start a new LeRobot dataset at `root` (must not exist unless overwrite=True), v3.0 unless
    `codebase_version="v2.1"` (the layout LeRobot 0.3.3 writes, which openpi reads).

    `features`: name -> {"dtype", "shape", "names"}; dtype "video" (mp4, `video_codec` "av1" or "h264") or
    "image" (PNG in parquet) for cameras (uint8 HWC frames), numeric dtypes otherwise (scalars as shape [1]).
    Options: chunks_size, data_files_size_in_mb, video_files_size_in_mb (v3.0 only), overwrite.
    """
    cls = _writer_class(codebase_version)
    return cls(root, fps, features, robot_type=robot_type, video_codec=video_codec, **kwargs)


def append_dataset(root: str | os.PathLike[str], **kwargs: Any) -> DatasetWriter:
    """A writer that adds episodes to the existing v3.0 or v2.1 dataset at `root`, in its own version
    (swapped in atomically on finalize)."""
    ds = open_dataset(root)
    if ds.version not in WRITABLE_VERSIONS:
        raise ValueError(f"{ds.root / 'meta' / 'info.json'}: can only append to {' or '.join(WRITABLE_VERSIONS)} "
                         f"datasets, this is {ds.version} (copy it into a new dataset first: chi0 data select)")
    info = ds.info
    codec = "av1"
    for k in ds.video_keys:
        codec = ds.features[k].get("info", {}).get("video.codec", "av1")
    user = {k: v for k, v in ds.features.items() if k not in DEFAULT_FEATURES}
    opts = {"chunks_size": info.get("chunks_size", DEFAULT_CHUNKS_SIZE),
            "data_files_size_in_mb": info.get("data_files_size_in_mb", DEFAULT_DATA_FILE_SIZE_MB),
            "video_files_size_in_mb": info.get("video_files_size_in_mb", DEFAULT_VIDEO_FILE_SIZE_MB)}
    opts.update(kwargs)
    ds.close()
    cls = _writer_class(ds.version)
    return cls(root, ds.fps, user, robot_type=ds.robot_type, video_codec=codec, _append_from=ds, **opts)
