"""A crash-safe episode recorder over the data layer's writer.

Robot time is the scarcest resource in DAgger, so a recording must survive the process dying
(SIGKILL, power loss, a segfault in a driver). The contract: once `save()` returns, that episode
is durable on disk and the dataset opens with it, whatever happens next.

How: the episode being recorded lives only in memory (so `discard()` is free and a crash loses at
most that episode); `save()` appends it with the data layer's writer and *finalizes* the dataset
before returning (create for the first episode, `append_dataset` afterwards). Each save therefore
ends with complete, consistent metadata on disk, and relies on the writer's finalize being atomic
(chi0.utils atomic writes) — `tests/dagger/test_recorder_crash.py` kills a recording child with
SIGKILL at random points to check exactly that.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

import chi0.data as data
from chi0.keys import ACTION_KEY, IMAGE_PREFIX
from chi0.utils import get_logger, recover_interrupted

log = get_logger(__name__)

INTERVENTION_FEATURE = {"dtype": "int64", "shape": [1], "names": None}
"""Per-frame `intervention`: 0 = the policy acted, 1 = the expert (human or scripted) acted."""


def features_from_observation(observation: Mapping[str, Any], action_dim: int, *,
                              image_dtype: str = "video", extra: Mapping[str, dict[str, Any]] | None = None,
                              ) -> dict[str, dict[str, Any]]:
    """LeRobot feature specs for recording `observation` + a `[action_dim]` action + `intervention`."""
    if image_dtype not in ("video", "image"):
        raise ValueError(f"image_dtype: expected 'video' or 'image', got {image_dtype!r}")
    feats: dict[str, dict[str, Any]] = {}
    for key, value in observation.items():
        if key == "task" or not key.startswith("observation."):
            continue
        arr = np.asarray(value)
        if key.startswith(IMAGE_PREFIX):
            if arr.dtype != np.uint8 or arr.ndim != 3:
                raise ValueError(f"observation {key!r}: expected a uint8 HWC image, got {arr.dtype} {arr.shape}")
            feats[key] = {"dtype": image_dtype, "shape": list(arr.shape), "names": ["height", "width", "channels"]}
        else:
            feats[key] = {"dtype": "float32", "shape": [int(arr.size)], "names": None}
    feats[ACTION_KEY] = {"dtype": "float32", "shape": [int(action_dim)], "names": None}
    feats["intervention"] = dict(INTERVENTION_FEATURE)
    for name, spec in (extra or {}).items():
        feats[name] = dict(spec)
    return feats


def _is_partial(root: Path) -> bool:
    """A folder left by a crash before the first episode became durable (no meta/info.json)."""
    if not root.is_dir() or (root / "meta" / "info.json").is_file():
        return False
    return all(p.name in ("meta", "data", "videos", "images") or p.name.startswith(".tmp-") for p in root.iterdir())


def _restore_swapped_out(root: Path) -> None:
    """`atomic_dir` replaces a folder with two renames (old aside, new in). A kill between them leaves
    no folder at `root` but the complete previous version at `.old-<name>.<pid>`: put it back."""
    recover_interrupted(root)


class EpisodeRecorder:
    """Buffers one episode in memory; `save()` makes it durable, `discard()` drops it.

    Opening a recorder on an existing dataset resumes it (new episodes are appended), so a
    collection restarted after a crash continues where the last durable episode ended.
    """

    def __init__(self, root: str | os.PathLike[str], *, fps: int, features: Mapping[str, dict[str, Any]],
                 robot_type: str | None = None, video_codec: str = "h264") -> None:
        self.root = Path(root)
        self.fps = int(fps)
        self.features = {k: dict(v) for k, v in features.items()}
        self.robot_type = robot_type
        self.video_codec = video_codec
        self._frames: list[dict[str, Any]] = []
        self.saved_episodes = 0
        self.discarded_episodes = 0
        _restore_swapped_out(self.root)
        if _is_partial(self.root):
            log.warning("%s: removing a partial dataset left by a crash before its first episode was saved",
                        self.root)
            shutil.rmtree(self.root)
        if (self.root / "meta" / "info.json").is_file():
            self._check_resume()

    def _check_resume(self) -> None:
        ds = data.open_dataset(self.root)
        for name, spec in self.features.items():
            have = ds.features.get(name)
            if have is None or have.get("dtype") != spec["dtype"] or list(have["shape"]) != list(spec["shape"]):
                raise ValueError(f"{self.root}: existing dataset's feature {name!r} is {have}, the recording "
                                 f"needs {spec}; record to a new folder")
        if ds.fps != self.fps:
            raise ValueError(f"{self.root}: existing dataset has fps {ds.fps}, the recording runs at {self.fps}")
        log.info("%s: resuming a dataset with %d episodes", self.root, ds.num_episodes)

    @property
    def frames_in_episode(self) -> int:
        return len(self._frames)

    def add_frame(self, frame: Mapping[str, Any]) -> None:
        """Buffer one frame (must hold every recorded feature and `task`)."""
        missing = [k for k in self.features if k not in frame]
        if missing or "task" not in frame:
            raise KeyError(f"recorder frame lacks {missing + ([] if 'task' in frame else ['task'])} "
                           f"(recording features: {sorted(self.features)})")
        out: dict[str, Any] = {"task": str(frame["task"])}
        for name, spec in self.features.items():
            value = frame[name]
            if spec["dtype"] in ("video", "image"):
                out[name] = np.array(value, dtype=np.uint8, copy=True)
            else:
                arr = np.asarray(value, dtype=np.dtype(spec["dtype"])).reshape(spec["shape"])
                out[name] = arr.copy()
        self._frames.append(out)

    def set_column(self, name: str, values: np.ndarray) -> None:
        """Fill a declared per-frame column of the buffered episode after the fact (e.g. progress
        labels that need the whole episode); `values` has one entry per buffered frame."""
        if name not in self.features:
            raise KeyError(f"recorder: column {name!r} is not a recording feature ({sorted(self.features)})")
        values = np.asarray(values)
        if len(values) != len(self._frames):
            raise ValueError(f"recorder: column {name!r} has {len(values)} values, the episode has "
                             f"{len(self._frames)} frames")
        spec = self.features[name]
        for frame, v in zip(self._frames, values, strict=True):
            frame[name] = np.asarray(v, dtype=np.dtype(spec["dtype"])).reshape(spec["shape"])

    def discard(self) -> int:
        """Drop the episode being recorded; returns how many frames were dropped."""
        n = len(self._frames)
        self._frames = []
        if n:
            self.discarded_episodes += 1
        return n

    def save(self, info: Mapping[str, Any] | None = None) -> int:
        """Write the buffered episode and finalize the dataset; durable when this returns.

        Returns the number of frames saved (0 and nothing written for an empty episode).
        """
        if not self._frames:
            return 0

        if (self.root / "meta" / "info.json").is_file():
            writer = data.append_dataset(self.root)
        else:
            writer = data.create_dataset(self.root, fps=self.fps, features=self.features,
                                         robot_type=self.robot_type, video_codec=self.video_codec)
        for frame in self._frames:
            writer.add_frame(frame)
        writer.save_episode(dict(info) if info else None)
        writer.finalize()
        n = len(self._frames)
        self._frames = []
        self.saved_episodes += 1
        return n
