"""Episodes held in memory in the form the estimator needs: observations, stages, progress.

The estimator looks at pairs of frames from one episode, at random spans, many times
per step; reading them from parquet/video each time would dominate the cost. An
`EpisodeTable` holds per-episode arrays (state vectors, optional small images, stage
index and ground-truth progress) loaded once from a LeRobot dataset or built directly
from arrays (synthetic data, tests, the simulator).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from chi0.data import open_dataset
from chi0.data.progress import stage_progress, time_progress
from chi0.keys import ENV_KEY, STATE_KEY

ANNOTATION_FILE = "chi0_stage_annotation.json"
STAGE_FORMULA = "stage_formula"
"""Progress computed here from `stage_index` with the k/S + (1/S)·pos/len formula (per contiguous run).

It is the default whenever a dataset has stages, so the estimator does not depend on how a
writer named its progress columns (the simulator and annotation agree on `stage_index`)."""

DEFAULT_STATE_KEYS = (STATE_KEY, ENV_KEY)


@dataclass
class EpisodeTable:
    """Per-episode arrays; list index i is the i-th loaded episode (its dataset index is `episode_index[i]`).

    `state[i]` float32 [T, D] (the state keys concatenated), `images[i]` camera -> uint8
    [T, H, W, 3] (may be empty), `stage_index[i]` int64 [T] or None when the data has no
    stages, `progress[i]` float32 [T] the progress the estimator learns (stage formula when
    stages exist), `tasks[i]` the episode's task string.
    """

    state: list[np.ndarray]
    progress: list[np.ndarray]
    stage_index: list[np.ndarray] | None = None
    num_stages: int = 1
    images: list[dict[str, np.ndarray]] = field(default_factory=list)
    episode_index: list[int] = field(default_factory=list)
    tasks: list[str] = field(default_factory=list)
    state_keys: tuple[str, ...] = (STATE_KEY,)
    progress_key: str = STAGE_FORMULA

    def __post_init__(self) -> None:
        n = len(self.state)
        if len(self.progress) != n:
            raise ValueError(f"EpisodeTable: {n} state arrays but {len(self.progress)} progress arrays")
        if self.stage_index is not None and len(self.stage_index) != n:
            raise ValueError(f"EpisodeTable: {n} state arrays but {len(self.stage_index)} stage_index arrays")
        if not self.episode_index:
            self.episode_index = list(range(n))
        if not self.tasks:
            self.tasks = [""] * n
        for i in range(n):
            self.state[i] = np.asarray(self.state[i], dtype=np.float32)
            if self.state[i].ndim != 2:
                raise ValueError(f"episode {self.episode_index[i]}: state must be [T, D], got {self.state[i].shape}")
            t = self.state[i].shape[0]
            self.progress[i] = np.asarray(self.progress[i], dtype=np.float32).reshape(-1)
            if self.progress[i].shape[0] != t:
                raise ValueError(f"episode {self.episode_index[i]}: progress has {self.progress[i].shape[0]} "
                                 f"frames, state has {t}")
            if self.stage_index is not None:
                self.stage_index[i] = np.asarray(self.stage_index[i], dtype=np.int64).reshape(-1)
                if self.stage_index[i].shape[0] != t:
                    raise ValueError(f"episode {self.episode_index[i]}: stage_index has "
                                     f"{self.stage_index[i].shape[0]} frames, state has {t}")
        if self.images and len(self.images) != n:
            raise ValueError(f"EpisodeTable: {n} episodes but images for {len(self.images)}")

    @property
    def num_episodes(self) -> int:
        return len(self.state)

    @property
    def lengths(self) -> list[int]:
        return [s.shape[0] for s in self.state]

    @property
    def state_dim(self) -> int:
        return int(self.state[0].shape[1])

    @property
    def camera_keys(self) -> tuple[str, ...]:
        return tuple(sorted(self.images[0])) if self.images else ()

    def stages(self, i: int) -> np.ndarray:
        """Stage index of episode i (zeros when the data has no stages)."""
        if self.stage_index is None:
            return np.zeros(self.state[i].shape[0], dtype=np.int64)
        return self.stage_index[i]

    def subset(self, rows: Sequence[int]) -> EpisodeTable:
        """The table restricted to the given rows (positions in this table, not dataset indices)."""
        rows = list(rows)
        return EpisodeTable(
            state=[self.state[r] for r in rows],
            progress=[self.progress[r] for r in rows],
            stage_index=None if self.stage_index is None else [self.stage_index[r] for r in rows],
            num_stages=self.num_stages,
            images=[self.images[r] for r in rows] if self.images else [],
            episode_index=[self.episode_index[r] for r in rows],
            tasks=[self.tasks[r] for r in rows],
            state_keys=self.state_keys,
            progress_key=self.progress_key,
        )


def _resize_images(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """uint8 [T, H, W, 3] -> uint8 [T, h, w, 3] (area interpolation) unless already that size."""
    if size is None or tuple(frames.shape[1:3]) == tuple(size):
        return frames
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float()
    y = F.interpolate(x, size=tuple(size), mode="area")
    return y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


def _episode_task(dataset: Any, arr: dict[str, Any], first: int) -> str:
    if hasattr(dataset, "task_of"):
        return str(dataset.task_of(first))
    task = arr.get("task")
    if isinstance(task, str):
        return task
    return str(dataset.frame(first).get("task", ""))


def _episode_images(dataset: Any, cam: str, e: int, first: int, length: int) -> np.ndarray:
    """uint8 [T, H, W, 3] of one camera: whole-episode video decode when possible, else frame by frame."""
    if cam in getattr(dataset, "video_keys", ()):
        return np.asarray(dataset.video_frames(cam, e), dtype=np.uint8)
    if hasattr(dataset, "image"):
        return np.stack([np.asarray(dataset.image(cam, i), dtype=np.uint8) for i in range(first, first + length)])
    return np.stack([np.asarray(dataset.frame(i)[cam], dtype=np.uint8) for i in range(first, first + length)])


def infer_num_stages(stage_index: Sequence[np.ndarray], dataset: Any = None) -> int:
    """Number of stages: from the dataset's metadata if it states one, else max index + 1."""
    root = getattr(dataset, "root", None)
    if root is not None:
        note = Path(root) / "meta" / ANNOTATION_FILE
        if note.is_file():
            return int(json.loads(note.read_text(encoding="utf-8"))["num_stages"])
    info = getattr(dataset, "info", None)
    if isinstance(info, dict):
        for key in ("num_stages", "chi0_num_stages"):
            if key in info:
                return int(info[key])
    return int(max(int(s.max()) if s.size else 0 for s in stage_index)) + 1


def load_table(dataset: Any, *, episodes: Sequence[int] | None = None,
               state_keys: Sequence[str] | None = None, camera_keys: Sequence[str] = (),
               image_size: tuple[int, int] | None = (64, 64), progress_key: str | None = None,
               num_stages: int | None = None, require_stages: bool = False) -> EpisodeTable:
    """Load episodes of a LeRobot dataset (a `chi0.data.Dataset` or its root) into an `EpisodeTable`.

    `state_keys` defaults to `observation.state` plus `observation.environment_state` when
    present. `progress_key` defaults to `STAGE_FORMULA` (progress recomputed from
    `stage_index`) when the dataset has stages, else the `progress_gt` column, else time
    progress ("time"); any other column name is read as is. Images (only for `camera_keys`)
    are read frame by frame and resized to `image_size`.
    """
    if isinstance(dataset, str | os.PathLike):
        dataset = open_dataset(dataset)
    features = dataset.features
    root = getattr(dataset, "root", "dataset")
    keys = tuple(state_keys) if state_keys else tuple(k for k in DEFAULT_STATE_KEYS if k in features)
    for k in keys:
        if k not in features:
            raise KeyError(f"{root}: state key {k!r} not in dataset features {sorted(features)}")
    if not keys:
        raise KeyError(f"{root}: dataset has none of the state keys {DEFAULT_STATE_KEYS}")
    for cam in camera_keys:
        if cam not in features:
            raise KeyError(f"{root}: camera {cam!r} not in dataset features (cameras: {dataset.camera_keys})")
    has_stages = "stage_index" in features
    if require_stages and not has_stages:
        raise KeyError(f"{root}: dataset has no 'stage_index' column (annotate it first: chi0 advantage annotate)")
    if progress_key is None:
        progress_key = STAGE_FORMULA if has_stages else ("progress_gt" if "progress_gt" in features else "time")
    if progress_key == STAGE_FORMULA and not has_stages:
        raise KeyError(f"{root}: progress {STAGE_FORMULA!r} needs a 'stage_index' column")
    if progress_key not in features and progress_key not in ("time", STAGE_FORMULA):
        raise KeyError(f"{root}: progress column {progress_key!r} not in dataset features")
    lengths = list(dataset.episode_lengths)
    eps = list(range(len(lengths))) if episodes is None else [int(e) for e in episodes]
    for e in eps:
        if not 0 <= e < len(lengths):
            raise ValueError(f"{root}: episode {e} does not exist (dataset has {len(lengths)} episodes)")
    starts = np.concatenate([[0], np.cumsum(lengths)])
    states, progresses, stages, images, tasks = [], [], [], [], []
    raw_stages = []
    for e in eps:
        arr = dataset.episode(e)
        cols = [np.asarray(arr[k], dtype=np.float32).reshape(lengths[e], -1) for k in keys]
        states.append(np.concatenate(cols, axis=1))
        if has_stages:
            raw_stages.append(np.asarray(arr["stage_index"], dtype=np.int64).reshape(-1))
        if progress_key == "time":
            progresses.append(time_progress(lengths[e]))
        elif progress_key == STAGE_FORMULA:
            progresses.append(None)  # derived below from stage_index once num_stages is known
        else:
            progresses.append(np.asarray(arr[progress_key], dtype=np.float32).reshape(-1))
        tasks.append(_episode_task(dataset, arr, int(starts[e])))
        if camera_keys:
            images.append({cam: _resize_images(_episode_images(dataset, cam, e, int(starts[e]), lengths[e]),
                                               image_size) for cam in camera_keys})
    if has_stages:
        if num_stages is None:
            num_stages = infer_num_stages(raw_stages, dataset)
        stages = raw_stages
        progresses = [p if p is not None else stage_progress(s, num_stages) for p, s in zip(progresses, stages)]
    return EpisodeTable(state=states, progress=progresses, stage_index=stages if has_stages else None,
                        num_stages=int(num_stages or 1), images=images, episode_index=eps, tasks=tasks,
                        state_keys=keys, progress_key=progress_key)
