"""Bad input gets an error naming the file and what was expected; a failed open modifies nothing."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from chi0.data import ChunkDataset, open_dataset
from chi0.data.video import VideoFileWriter


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def v30(lerobot_fixtures, tmp_path) -> Path:
    dst = tmp_path / "v30"
    shutil.copytree(lerobot_fixtures / "v30_aloha_video", dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dst


def _edit_info(root: Path, fn) -> None:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    fn(info)
    path.write_text(json.dumps(info))


def _fails_unchanged(root: Path, exc: type[BaseException], match: str) -> None:
    before = _digest(root)
    with pytest.raises(exc, match=match):
        ds = open_dataset(root)
        ds.video_frames("observation.images.top", ds.num_episodes - 1)
    assert _digest(root) == before


def test_unknown_version(v30):
    _edit_info(v30, lambda i: i.update(codebase_version="v9.9"))
    _fails_unchanged(v30, ValueError, r"info.json.*unknown codebase_version 'v9.9'")


def test_missing_files(v30, tmp_path):
    (v30 / "data" / "chunk-000" / "file-000.parquet").unlink()
    _fails_unchanged(v30, FileNotFoundError, r"data/chunk-000/file-000.parquet")
    with pytest.raises(FileNotFoundError, match="info.json"):
        open_dataset(tmp_path)
    with pytest.raises(FileNotFoundError, match="not found"):
        open_dataset(tmp_path / "nowhere")


def test_missing_video(v30):
    (v30 / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4").unlink()
    _fails_unchanged(v30, FileNotFoundError, r"observation.images.top/chunk-000/file-000.mp4")


def test_shape_disagrees_with_data(v30):
    _edit_info(v30, lambda i: i["features"]["observation.state"].update(shape=[7]))
    _fails_unchanged(v30, ValueError, r"file-000.parquet.*'observation.state'.*\[14\].*\[7\]")


def test_length_disagrees_with_data(lerobot_fixtures, tmp_path):
    dst = tmp_path / "v21"
    shutil.copytree(lerobot_fixtures / "v21_aloha_video", dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    path = dst / "meta" / "episodes.jsonl"
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    rows[1]["length"] = 50
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    _fails_unchanged(dst, ValueError, r"episode_000001.parquet: episode 1 has 55 frames.*length 50")


def test_video_shorter_than_metadata(v30):
    # replace the top camera's mp4 by one holding only 100 of the 126 frames
    path = v30 / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4"
    path.unlink()
    w = VideoFileWriter(path, 50, 48, 64, "av1")
    for _ in range(100):
        w.add(np.zeros((48, 64, 3), np.uint8))
    w.close()
    ds = open_dataset(v30)
    ds.video_frames("observation.images.top", 0)  # inside the short file: fine
    with pytest.raises(ValueError, match=r"file-000.mp4: no frame at 2\.\d+s.*shorter than its metadata"):
        ds.video_frames("observation.images.top", 2)


def test_index_out_of_range(lerobot_fixtures):
    ds = open_dataset(lerobot_fixtures / "v30_state_only")
    with pytest.raises(IndexError, match="episode index 2 out of range"):
        ds.episode(2)
    with pytest.raises(ValueError, match="frame index 45 out of range"):
        ds.frame(45)
    with pytest.raises(IndexError, match="episode 5 out of range"):
        ChunkDataset(ds, 10, episodes=[0, 5])
    with pytest.raises(KeyError, match="camera keys"):
        ChunkDataset(ds, 10, camera_keys=["observation.images.top"])
