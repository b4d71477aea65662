"""Small synthetic dual-arm datasets for the augmentation tests (mirror, time scaling), written with chi0's own
writer (fast, fully known content). The fixtures `image_dataset` / `video_dataset` reach the tests through
conftest.py; the builder and its constants are imported from here (conftest's own `H`, `W`, `LENGTHS` differ)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

H, W = 12, 16
LENGTHS = (9, 7, 11)


def make_dataset(root: Path, *, camera_dtype: str = "image", lengths=LENGTHS, seed: int = 0,
                 cameras=("top", "left_wrist", "right_wrist"), env_dim: int = 0) -> Path:
    from chi0.data import create_dataset

    rng = np.random.default_rng(seed)
    features = {
        "observation.state": {"dtype": "float32", "shape": [14], "names": None},
        "action": {"dtype": "float32", "shape": [14], "names": None},
        "stage_index": {"dtype": "int64", "shape": [1], "names": None},
        "progress_gt": {"dtype": "float32", "shape": [1], "names": None},
    }
    if env_dim:
        features["observation.environment_state"] = {"dtype": "float32", "shape": [env_dim], "names": None}
    for cam in cameras:
        features[f"observation.images.{cam}"] = {"dtype": camera_dtype, "shape": [H, W, 3], "names": None}
    writer = create_dataset(root, fps=10, features=features, video_codec="h264")
    for length in lengths:
        for t in range(length):
            frame = {
                "observation.state": rng.normal(size=14).astype(np.float32),
                "action": rng.normal(size=14).astype(np.float32),
                "stage_index": np.int64(0 if t < length // 2 else 1),
                "progress_gt": np.float32(t / length),
                "task": "transfer the cube",
            }
            if env_dim:
                frame["observation.environment_state"] = rng.normal(size=env_dim).astype(np.float32)
            for i, cam in enumerate(cameras):
                # smooth, asymmetric content so a flip is visible and video coding stays accurate
                x = np.linspace(0, 255, W)[None, :, None]
                y = np.linspace(0, 64, H)[:, None, None]
                img = (x * (0.3 + 0.2 * i) + y + 5 * t) % 256
                frame[f"observation.images.{cam}"] = np.broadcast_to(img, (H, W, 3)).astype(np.uint8).copy()
            writer.add_frame(frame)
        writer.save_episode({"success": True})
    writer.finalize()
    return root


@pytest.fixture
def image_dataset(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "src_images")


@pytest.fixture
def video_dataset(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "src_video", camera_dtype="video")
