"""Synthetic datasets for the data tests: content given by formulas so every value can be checked."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from chi0.data import create_dataset

from .augment_data import image_dataset, video_dataset  # noqa: F401  (fixtures of the augmentation tests)

H, W = 16, 24
LENGTHS = [12, 9, 15, 7]
TASKS = ["pick", "place", "pick", "wipe"]


def state(ep: int, t: int) -> np.ndarray:
    return (ep * 100 + t + np.arange(4) / 8).astype(np.float32)


def action(ep: int, t: int) -> np.ndarray:
    return (-(ep * 100 + t) - np.arange(3) / 4).astype(np.float32)


def top(ep: int, t: int) -> np.ndarray:
    return np.broadcast_to(np.array([(16 * t) % 256, (50 * ep) % 256, 128], np.uint8), (H, W, 3)).copy()


def wrist(ep: int, t: int) -> np.ndarray:
    # a non-constant image so PNG exactness is meaningful
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = (np.arange(W)[None, :] * 7 + t) % 256
    img[..., 1] = (np.arange(H)[:, None] * 11 + ep) % 256
    img[..., 2] = (t * ep) % 256
    return img


FEATURES: dict[str, dict[str, Any]] = {
    "observation.state": {"dtype": "float32", "shape": [4], "names": [f"s{i}" for i in range(4)]},
    "action": {"dtype": "float32", "shape": [3], "names": [f"a{i}" for i in range(3)]},
    "observation.images.top": {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
    "observation.images.wrist": {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
    "stage_index": {"dtype": "int64", "shape": [1], "names": None},
    "advantage_indicator": {"dtype": "bool", "shape": [1], "names": None},
}


def frame(ep: int, t: int) -> dict[str, Any]:
    return {
        "observation.state": state(ep, t),
        "action": action(ep, t),
        "observation.images.top": top(ep, t),
        "observation.images.wrist": wrist(ep, t),
        "stage_index": np.int64(t // 4),
        "advantage_indicator": bool(t % 2),
        "task": TASKS[ep],
    }


def write_synthetic(root: Path, *, lengths: list[int] = LENGTHS, codec: str = "av1", small_files: bool = True,
                    features: dict[str, dict[str, Any]] | None = None) -> Path:
    opts: dict[str, Any] = {}
    if small_files:  # force several data/video files per chunk and several chunks
        opts = {"chunks_size": 2, "data_files_size_in_mb": 0.0005, "video_files_size_in_mb": 0.00001}
    feats = features or FEATURES
    w = create_dataset(root, fps=10, features=feats, robot_type="test_bot", video_codec=codec, **opts)
    for ep, n in enumerate(lengths):
        for t in range(n):
            w.add_frame({k: v for k, v in frame(ep, t).items() if k in feats or k == "task"})
        w.save_episode({"success": ep % 2 == 0, "score": float(10 * ep)})
    return w.finalize()


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A chi0-written v3.0 dataset (read-only for tests: copy it before changing anything)."""
    return write_synthetic(tmp_path_factory.mktemp("synthetic") / "ds")
