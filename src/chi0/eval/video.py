"""MP4 videos of simulated trials (`chi0 eval sim --video K`): what the policy did, next to its records.

`RecordingRobot` wraps the simulated robot a trial runs on: after the reset and after every control tick
it renders one camera of the MuJoCo scene (whatever the policy observes, state or pixels) and appends the
frame to an H.264 mp4 at the control rate. The file is written under a temporary name and moved into
place when the trial ends, so an interrupted trial leaves no half video.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from chi0.data.video import VideoFileWriter

VIDEO_SIZE = (240, 320)  # H, W (even, for yuv420p)


def video_path(records: Path, variant: str, seed: int) -> Path:
    """`<records stem>.<variant>.seed<seed>.mp4` beside the records file."""
    safe = "".join(c if c.isalnum() or c in "-_+" else "_" for c in variant)
    return records.with_name(f"{records.stem}.{safe}.seed{seed}.mp4")


class RecordingRobot:
    """A simulated robot that films itself: every other attribute is the wrapped robot's."""

    def __init__(self, robot: Any, path: Path, *, camera: str = "top", size: tuple[int, int] = VIDEO_SIZE) -> None:
        self._robot = robot
        self._env = getattr(robot.env, "unwrapped", robot.env)
        self._camera = camera
        self._size = size
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp.mp4")
        fps = max(1, round(1.0 / float(robot.control_period)))
        self._writer = VideoFileWriter(self._tmp, fps, size[0], size[1], codec="h264")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)

    def _film(self) -> None:
        frame = self._env.render_camera(self._camera, size=self._size)
        self._writer.add(np.ascontiguousarray(frame, dtype=np.uint8))

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        obs = self._robot.reset(*args, **kwargs)
        self._film()
        return obs

    def act(self, action: np.ndarray) -> None:
        self._robot.act(action)
        self._film()

    def finish(self) -> Path:
        """Close the video and move it into place; returns its path."""
        self._writer.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._writer.close()
        self._tmp.unlink(missing_ok=True)
