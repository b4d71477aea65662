"""Videos of simulated trials (`chi0 eval sim --video K`): what the policy did, next to its records.

`RecordingRobot` wraps the simulated robot a trial runs on: after the reset and after every control tick
(or every `every`-th one) it renders one camera of the MuJoCo scene (whatever the policy observes, state
or pixels) and appends the frame to the video: an H.264 MP4 at the control rate (the default), or a small
looping GIF (`fmt="gif"`, what a markdown report can embed; Pillow picks a palette per frame). The file
is written under a temporary name and moved into place when the trial ends, so an interrupted trial
leaves no half video.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image  # a dependency of matplotlib, so always installed with chi0

from chi0.data.video import VideoFileWriter

VIDEO_SIZE = (240, 320)  # H, W (even, for yuv420p)
VIDEO_FORMATS = ("mp4", "gif")


def video_path(records: Path, variant: str, seed: int, fmt: str = "mp4") -> Path:
    """`<records stem>.<variant>.seed<seed>.<fmt>` beside the records file."""
    safe = "".join(c if c.isalnum() or c in "-_+" else "_" for c in variant)
    return records.with_name(f"{records.stem}.{safe}.seed{seed}.{fmt}")


class GifWriter:
    """Frames kept in memory (short, small clips) and written as one looping GIF on `close`."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = Path(path)
        self._ms = max(20, round(1000.0 / fps / 10) * 10)  # GIF delays are in 1/100 s; browsers floor at 20 ms
        self._frames: list[Image.Image] = []

    def add(self, frame: np.ndarray) -> None:
        self._frames.append(Image.fromarray(frame, mode="RGB"))

    def close(self) -> None:
        if self._frames:
            self._frames[0].save(self.path, format="GIF", save_all=True, append_images=self._frames[1:],
                                 duration=self._ms, loop=0, optimize=True)
        self._frames = []


class RecordingRobot:
    """A simulated robot that films itself: every other attribute is the wrapped robot's.

    `every`: film the reset and every `every`-th control tick (the video plays at the control
    rate / `every`, i.e. in real time); `fmt`: "mp4" or "gif".
    """

    def __init__(self, robot: Any, path: Path, *, camera: str = "top", size: tuple[int, int] = VIDEO_SIZE,
                 every: int = 1, fmt: str = "mp4") -> None:
        if fmt not in VIDEO_FORMATS:
            raise ValueError(f"video format {fmt!r}: expected one of {', '.join(VIDEO_FORMATS)}")
        if every < 1:
            raise ValueError(f"video every: must be >= 1 tick, got {every}")
        self._robot = robot
        self._env = getattr(robot.env, "unwrapped", robot.env)
        self._camera = camera
        self._size = size
        self._every = every
        self._ticks = 0
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp.{fmt}")
        fps = 1.0 / float(robot.control_period) / every
        self._writer: Any = (GifWriter(self._tmp, fps) if fmt == "gif"
                             else VideoFileWriter(self._tmp, max(1, round(fps)), size[0], size[1], codec="h264"))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)

    def _film(self) -> None:
        frame = self._env.render_camera(self._camera, size=self._size)
        self._writer.add(np.ascontiguousarray(frame, dtype=np.uint8))

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        obs = self._robot.reset(*args, **kwargs)
        self._ticks = 0
        self._film()
        return obs

    def act(self, action: np.ndarray) -> None:
        self._robot.act(action)
        self._ticks += 1
        if self._ticks % self._every == 0:
            self._film()

    def finish(self) -> Path:
        """Close the video and move it into place; returns its path."""
        self._writer.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._writer.close()
        self._tmp.unlink(missing_ok=True)
