"""mp4 video for LeRobot datasets with PyAV: encode (AV1 by default), decode, seek, copy packets.

LeRobot v3.0 stores several episodes back to back in one mp4 per camera; frame t of episode e is at
`from_timestamp[e] + t/fps` inside that file. Reading therefore means: seek to the keyframe at or before
the first wanted time, decode forward, and keep the frames whose presentation time matches. Copying
episodes between datasets (split/select/merge) moves compressed packets instead of re-encoding, so
frames stay bit-identical; that needs every episode to start on a keyframe, which the encoder here
forces and LeRobot's per-episode encoding guarantees.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints a banner per encoder otherwise (1 = errors only)

import av

# chi0 codec name (stored in info.json `video.codec`) -> (PyAV encoder, encoder options)
ENCODERS: dict[str, tuple[str, dict[str, str]]] = {
    # LeRobot's defaults: libsvtav1, yuv420p, g=2, crf=30. Preset 8 keeps encoding fast on a CPU.
    "av1": ("libsvtav1", {"g": "2", "crf": "30", "preset": "8"}),
    # H.264 without B-frames so packet order equals display order (simple episode copies).
    "h264": ("libx264", {"g": "2", "crf": "23", "preset": "veryfast", "bf": "0", "tune": "zerolatency"}),
}
CODEC_ALIASES = {"libsvtav1": "av1", "libaom-av1": "av1", "av1": "av1", "libx264": "h264", "h264": "h264"}


def codec_name(codec: str) -> str:
    key = CODEC_ALIASES.get(codec.lower())
    if key is None:
        raise ValueError(f"video codec {codec!r} not supported for writing (use 'av1' or 'h264')")
    return key


class VideoFileWriter:
    """Encode RGB frames into one mp4; frame n gets presentation time n/fps (episodes back to back)."""

    def __init__(self, path: Path, fps: int, height: int, width: int, codec: str = "av1") -> None:
        if height % 2 or width % 2:
            raise ValueError(f"{path}: video frames must have even height and width for yuv420p, got {height}x{width}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.codec = codec_name(codec)
        encoder, options = ENCODERS[self.codec]
        self.fps = int(fps)
        self.height, self.width = int(height), int(width)
        self._container = av.open(str(self.path), mode="w")
        self._stream = self._container.add_stream(encoder, rate=self.fps)
        self._stream.width, self._stream.height = self.width, self.height
        self._stream.pix_fmt = "yuv420p"
        self._stream.options = dict(options)
        self.frames_written = 0
        self.bytes_written = 0
        self._force_key = True

    def start_episode(self) -> None:
        """Make the next frame a keyframe so the episode can be cut out without re-encoding."""
        self._force_key = True

    def add(self, image: np.ndarray) -> None:
        if image.shape != (self.height, self.width, 3) or image.dtype != np.uint8:
            raise ValueError(f"{self.path}: expected a uint8 frame of shape {(self.height, self.width, 3)}, "
                             f"got {image.dtype} {tuple(image.shape)}")
        rgb = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
        frame = rgb.reformat(format="yuv420p", threads=1)  # see VideoReader._container on thread pools and fork
        frame.pts = self.frames_written
        frame.time_base = Fraction(1, self.fps)
        if self._force_key:
            frame.pict_type = av.video.frame.PictureType.I
            self._force_key = False
        self._mux(self._stream.encode(frame))
        self.frames_written += 1

    def _mux(self, packets: list[Any]) -> None:
        for packet in packets:
            self.bytes_written += packet.size
            self._container.mux(packet)

    def close(self) -> None:
        if self._container is None:
            return
        self._mux(self._stream.encode(None))
        self._container.close()
        self._container = None


def _open_input(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: video file not found")
    try:
        return av.open(str(path))
    except av.error.FFmpegError as exc:
        raise ValueError(f"{path}: not a readable video ({exc})") from None


_INHERITED: list[Any] = []  # containers a forked process inherited; never closed (see VideoReader)


class VideoReader:
    """Decode frames at given times from mp4 files, keeping a few containers open (per process)."""

    def __init__(self, max_open: int = 8, threads: int = 1) -> None:
        self.max_open = max_open
        self.threads = threads
        self._open: OrderedDict[Path, Any] = OrderedDict()
        self._pid = os.getpid()

    def _container(self, path: Path) -> Any:
        if self._pid != os.getpid():
            # Forked DataLoader worker: the parent's decoders own threads that do not exist here, so
            # closing (or garbage-collecting) them would wait forever. Keep them referenced, never touch them.
            _INHERITED.extend(self._open.values())
            self._open = OrderedDict()
            self._pid = os.getpid()
        if path in self._open:
            self._open.move_to_end(path)
            return self._open[path]
        container = _open_input(path)
        # Decode in the calling thread: DataLoader workers give the parallelism, and FFmpeg thread pools
        # that exist when a process forks leave the child's copies deadlocked.
        container.streams.video[0].codec_context.thread_count = self.threads
        self._open[path] = container
        while len(self._open) > self.max_open:
            _, old = self._open.popitem(last=False)
            old.close()
        return container

    def close(self) -> None:
        if self._pid != os.getpid():
            _INHERITED.extend(self._open.values())
        else:
            for c in self._open.values():
                c.close()
        self._open.clear()

    def read(self, path: Path, timestamps: np.ndarray | list[float], fps: float) -> np.ndarray:
        """uint8 [N, H, W, 3] frames whose presentation times match `timestamps` (seconds) in `path`."""
        path = Path(path)
        ts = np.asarray(timestamps, dtype=np.float64)
        if ts.size == 0:
            raise ValueError(f"{path}: no timestamps requested")
        tol = 0.5 / float(fps)
        container = self._container(path)
        stream = container.streams.video[0]
        tb = float(stream.time_base)
        lo, hi = float(ts.min()), float(ts.max())
        frames = self._decode_span(container, stream, tb, lo, hi, tol)
        if not frames or frames[0][0] > lo + tol:
            # the seek landed past the start (odd keyframe index): decode from the file's beginning
            frames = self._decode_span(container, stream, tb, -1.0, hi, tol, seek=False)
        times = np.array([t for t, _ in frames])
        if times.size == 0:
            raise ValueError(f"{path}: no decodable frames between {lo:.4f}s and {hi:.4f}s")
        pos = np.searchsorted(times, ts)
        out = []
        for want, p in zip(ts, pos, strict=True):
            cands = [i for i in (p - 1, p) if 0 <= i < len(times)]
            best = min(cands, key=lambda i: abs(times[i] - want))
            if abs(times[best] - want) > tol:
                last = times[-1]
                raise ValueError(f"{path}: no frame at {want:.4f}s (nearest {times[best]:.4f}s, last decoded "
                                 f"{last:.4f}s): the video is shorter than its metadata says or misaligned")
            out.append(frames[best][1])
        return np.stack(out)

    def _decode_span(self, container: Any, stream: Any, tb: float, lo: float, hi: float, tol: float,
                     seek: bool = True) -> list[tuple[float, np.ndarray]]:
        target = max(lo - tol, 0.0)
        container.seek(int(target / tb) if seek else 0, stream=stream, backward=True, any_frame=False)
        frames: list[tuple[float, np.ndarray]] = []
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = frame.pts * tb
            if t < lo - tol:
                continue
            if t > hi + tol:
                break
            # threads=1: swscale's own thread pool would deadlock forked DataLoader workers
            frames.append((t, frame.reformat(format="rgb24", threads=1).to_ndarray()))
        return frames


def count_frames(path: Path) -> int:
    """Number of video packets (= frames) in `path`, without decoding."""
    with _open_input(Path(path)) as c:
        stream = c.streams.video[0]
        return sum(1 for p in c.demux(stream) if p.size)


def stream_signature(path: Path) -> tuple[Any, ...]:
    """What must agree for packets of two mp4s to share one stream: codec, size, pixel format, extradata."""
    with _open_input(Path(path)) as c:
        cc = c.streams.video[0].codec_context
        return cc.codec.name, cc.width, cc.height, cc.format.name if cc.format else None, bytes(cc.extradata or b"")


class PacketCopier:
    """Build one mp4 from episode spans of other mp4s by moving packets (no re-encoding)."""

    def __init__(self, path: Path, template_path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(self.path), mode="w")
        with _open_input(Path(template_path)) as src:
            self._stream = self._container.add_stream_from_template(src.streams.video[0], opaque=True)
        self.duration_s = 0.0
        self.bytes_written = 0
        self.frames_written = 0

    def copy_span(self, src_path: Path, from_ts: float, length: int, fps: float) -> None:
        """Append frames [from_ts, from_ts + length/fps) of `src_path`; its first must be a keyframe."""
        tol = 0.5 / float(fps)
        with _open_input(Path(src_path)) as src:
            in_stream = src.streams.video[0]
            tb = in_stream.time_base
            start_pts: int | None = None
            offset = round(self.frames_written / float(fps) / float(tb))
            src.seek(max(int((from_ts - tol) / float(tb)), 0), stream=in_stream, backward=True)
            n = 0
            for packet in src.demux(in_stream):
                if packet.pts is None or not packet.size:
                    continue
                t = float(packet.pts * tb)
                if t < from_ts - tol:
                    continue
                if n >= length:
                    break
                if start_pts is None:
                    if not packet.is_keyframe:
                        raise ValueError(f"{src_path}: episode at {from_ts:.4f}s does not start on a keyframe")
                    start_pts = packet.pts
                shift = offset - start_pts
                packet.pts = packet.pts + shift
                packet.dts = (packet.dts if packet.dts is not None else packet.pts - shift) + shift
                packet.stream = self._stream
                self.bytes_written += packet.size
                self._container.mux(packet)
                n += 1
        if n != length:
            raise ValueError(f"{src_path}: expected {length} frames from {from_ts:.4f}s, found {n} "
                             "(video shorter than its metadata says)")
        self.frames_written += length

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
            self._container = None
