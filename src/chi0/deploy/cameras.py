"""Cameras for real robots: `--camera top=/dev/video0,wrist=fake` → named frame sources.

A camera is read on its own thread and `read()` returns the newest frame (uint8 HWC RGB) without
waiting, so a slow or stalled camera never stretches a control tick. Devices are opened with PyAV
(`v4l2` on Linux; any FFmpeg input URL works too). `fake` is a synthetic moving pattern for tests
and dry runs: real frames, no device.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from chi0.utils import get_logger

__all__ = ["FakeCamera", "PyAVCamera", "open_cameras", "parse_camera_spec"]

log = get_logger(__name__)


def parse_camera_spec(spec: str | None) -> dict[str, str]:
    """`top=/dev/video0,wrist=fake` → {"top": "/dev/video0", "wrist": "fake"}."""
    out: dict[str, str] = {}
    for item in (p for p in (spec or "").split(",") if p):
        name, sep, device = item.partition("=")
        if not sep or not name or not device:
            raise ValueError(f"--camera: expected NAME=DEVICE items (e.g. top=/dev/video0), got {item!r}")
        out[name] = device
    return out


class FakeCamera:
    """A synthetic `[H, W, 3]` uint8 frame that changes every read (a moving gradient)."""

    def __init__(self, size: tuple[int, int] = (96, 128)) -> None:
        self.size = size
        self._n = 0

    def read(self) -> np.ndarray:
        h, w = self.size
        self._n += 1
        x = (np.arange(w)[None, :] + self._n) % 256
        y = np.arange(h)[:, None] % 256
        return np.stack([np.broadcast_to(x, (h, w)), np.broadcast_to(y, (h, w)),
                         np.full((h, w), self._n % 256)], axis=-1).astype(np.uint8)

    def close(self) -> None:
        pass


class PyAVCamera:
    """A V4L2 (or FFmpeg URL) camera decoded by PyAV on a background thread; `read()` = newest frame."""

    def __init__(self, device: str, *, size: tuple[int, int] | None = None, fps: int = 30,
                 open_timeout_s: float = 5.0) -> None:
        import av

        options = {"framerate": str(fps)}
        if size:
            options["video_size"] = f"{size[1]}x{size[0]}"
        try:
            self._container = av.open(device, format="v4l2" if device.startswith("/dev/") else None, options=options)
        except (OSError, av.error.FFmpegError) as exc:  # type: ignore[attr-defined]
            raise ValueError(f"--camera: cannot open {device!r}: {exc}") from exc
        self.device = device
        self._frame: np.ndarray | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera-{device}", daemon=True)
        self._thread.start()
        if not self._ready.wait(open_timeout_s):
            self.close()
            raise TimeoutError(f"--camera: {device!r} gave no frame within {open_timeout_s:g} s")

    def _run(self) -> None:
        try:
            for frame in self._container.decode(video=0):
                self._frame = frame.to_ndarray(format="rgb24")
                self._ready.set()
                if self._stop.is_set():
                    break
        except Exception as exc:  # a camera unplugged mid-run: keep the last frame, say so once
            log.warning("camera %s stopped: %s", self.device, exc)

    def read(self) -> np.ndarray:
        assert self._frame is not None
        return self._frame

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        self._container.close()


def open_cameras(spec: dict[str, str]) -> dict[str, Any]:
    cams: dict[str, Any] = {}
    try:
        for name, device in spec.items():
            cams[name] = FakeCamera() if device == "fake" else PyAVCamera(device)
    except BaseException:
        for cam in cams.values():
            cam.close()
        raise
    return cams

