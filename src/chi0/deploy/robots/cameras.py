"""Cameras for real robots: `--camera top=/dev/video0,wrist=fake` → named frame sources.

A camera is read on its own thread and `read()` returns the newest frame (uint8 HWC RGB) without
waiting, so a slow or stalled camera never stretches a control tick. Devices are opened with PyAV
(`v4l2` on Linux; any FFmpeg input URL works too). A device may carry its capture size and rate:
`/dev/v4l/by-id/usb-…-video-index0@640x480@30` (width x height, then fps). `fake` is a synthetic
moving pattern for tests and dry runs: real frames, no device.

`frame_age()` is how long ago the frame last changed: a camera unplugged mid-run keeps returning
its last frame from `read()`, and a robot driver stops the run when that age passes its limit.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from chi0.utils import get_logger

__all__ = ["FakeCamera", "PyAVCamera", "check_camera_frames", "open_cameras", "parse_camera_spec",
           "parse_device"]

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


def parse_device(device: str) -> tuple[str, tuple[int, int] | None, int | None]:
    """`/dev/video0@640x480@30` → ("/dev/video0", (480, 640), 30); the suffixes are optional."""
    path, *opts = device.split("@")
    size: tuple[int, int] | None = None
    fps: int | None = None
    for opt in opts:
        w, x, h = opt.partition("x")
        if x and w.isdigit() and h.isdigit():
            size = (int(h), int(w))
        elif opt.isdigit():
            fps = int(opt)
        else:
            raise ValueError(f"--camera: {device!r}: expected DEVICE[@WIDTHxHEIGHT][@FPS], got {opt!r}")
    return path, size, fps


class FakeCamera:
    """A synthetic `[H, W, 3]` uint8 frame that changes every read (a moving gradient).

    `freeze()` makes it behave like an unplugged USB camera: `read()` keeps returning the last frame.
    """

    def __init__(self, size: tuple[int, int] = (96, 128)) -> None:
        self.size = size
        self._n = 0
        self._frozen_at: float | None = None
        self._last: np.ndarray | None = None

    def freeze(self) -> None:
        self._frozen_at = time.monotonic()

    def frame_age(self) -> float:
        return 0.0 if self._frozen_at is None else time.monotonic() - self._frozen_at

    def read(self) -> np.ndarray:
        if self._frozen_at is not None and self._last is not None:
            return self._last
        h, w = self.size
        self._n += 1
        x = (np.arange(w)[None, :] + self._n) % 256
        y = np.arange(h)[:, None] % 256
        self._last = np.stack([np.broadcast_to(x, (h, w)), np.broadcast_to(y, (h, w)),
                               np.full((h, w), self._n % 256)], axis=-1).astype(np.uint8)
        return self._last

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
        self._frame_t = time.monotonic()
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
                self._frame_t = time.monotonic()
                self._ready.set()
                if self._stop.is_set():
                    break
        except Exception as exc:  # a camera unplugged mid-run: keep the last frame, say so once
            log.warning("camera %s stopped: %s", self.device, exc)

    def read(self) -> np.ndarray:
        assert self._frame is not None
        return self._frame

    def frame_age(self) -> float:
        """Seconds since the decoder last produced a frame (grows once the device is unplugged)."""
        return time.monotonic() - self._frame_t

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        self._container.close()


def open_cameras(spec: dict[str, str]) -> dict[str, Any]:
    """Open every camera of `{name: device}` (all or none: a failure closes those already open)."""
    cams: dict[str, Any] = {}
    try:
        for name, device in spec.items():
            if device == "fake":
                cams[name] = FakeCamera()
                continue
            path, size, fps = parse_device(device)
            cams[name] = PyAVCamera(path, size=size, fps=fps or 30)
    except BaseException:
        for cam in cams.values():
            cam.close()
        raise
    return cams



def check_camera_frames(cams: dict[str, Any]) -> None:
    """Every camera gives a uint8 HxWx3 frame now: checked before a robot enables its motors."""
    for name, cam in cams.items():
        frame = cam.read()
        if frame is None or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            shape = None if frame is None else (frame.shape, frame.dtype)
            raise ValueError(f"--camera {name}: expected an HxWx3 uint8 frame, got {shape}")
