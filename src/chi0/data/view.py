"""`chi0 data view`: one episode of a LeRobot dataset in the Rerun viewer (as LeRobot's own viewer does).

Logged on two timelines, `frame_index` (sequence) and `timestamp` (seconds):

- `cameras/<name>` — every camera stream, decoded frame by frame (`rr.Image`);
- `state/<i>`, `action/<i>` (and `environment_state/<i>`) — one curve per dimension (names from the
  dataset's feature names when it has them), sent as columns, so long episodes log fast;
- `labels/<column>` — the χ0 columns when present: `stage_index`, `stage_progress_gt`, `progress_gt`,
  `advantage`, `advantage_indicator`, `intervention` (and any other scalar column);
- `task` — the episode's task as a text document.

Writes an `.rrd` recording (open it with `rerun FILE.rrd`), or serves the web viewer with `serve=True`.
`rerun-sdk` is an optional extra: `pip install 'chi0[view]'`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from chi0.data.dataset import open_dataset
from chi0.keys import ACTION_KEY, ENV_KEY, INDICATOR_KEY, STATE_KEY, camera_name
from chi0.utils import get_logger, progress

log = get_logger(__name__)

CURVES = {STATE_KEY: "state", ACTION_KEY: "action", ENV_KEY: "environment_state"}
LABELS = ("stage_index", "stage_progress_gt", "progress_gt", "advantage", INDICATOR_KEY, "intervention")
SKIP = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def _rerun() -> Any:
    try:
        import rerun as rr
    except ImportError:
        raise ValueError("chi0 data view needs rerun-sdk: pip install 'chi0[view]' (or pip install rerun-sdk)") \
            from None
    return rr


def _names(spec: dict[str, Any], dim: int) -> list[str]:
    names = spec.get("names")
    if isinstance(names, dict):  # LeRobot's {"motors": [...]} form
        names = next(iter(names.values()), None)
    if isinstance(names, list) and len(names) == dim and all(isinstance(n, str) for n in names):
        return [str(n) for n in names]
    return [str(i) for i in range(dim)]


def log_episode(ds: Any, episode: int, rec: Any) -> dict[str, Any]:
    """Log episode `episode` of the opened dataset `ds` into the recording stream `rec`; returns what it logged."""
    rr = _rerun()
    ep = ds.episode(episode)
    frames = np.asarray(ep["frame_index"], dtype=np.int64)
    seconds = np.asarray(ep["timestamp"], dtype=np.float64)
    times = [rr.TimeColumn("frame_index", sequence=frames), rr.TimeColumn("timestamp", duration=seconds)]
    logged: dict[str, Any] = {"episode": episode, "frames": len(frames), "curves": [], "labels": [], "cameras": []}
    for key, values in ep.items():
        if key in SKIP:
            continue
        arr = np.asarray(values)
        if arr.dtype.kind not in "biuf":
            continue
        arr = arr.reshape(len(frames), -1).astype(np.float64)
        if key in CURVES:
            base = CURVES[key]
            for i, name in enumerate(_names(ds.features.get(key, {}), arr.shape[1])):
                rec.send_columns(f"{base}/{name}", indexes=times, columns=rr.Scalars.columns(scalars=arr[:, i]))
            logged["curves"].append(key)
        elif arr.shape[1] == 1:
            rec.send_columns(f"labels/{key}", indexes=times, columns=rr.Scalars.columns(scalars=arr[:, 0]))
            logged["labels"].append(key)
    task = ds.tasks[int(ep["task_index"][0])] if len(frames) else ""
    rec.log("task", rr.TextDocument(task), static=True)
    start = int(ds.episode_from_index[episode])
    for cam in ds.camera_keys:
        name = camera_name(cam)
        stream = (ds.video_frames(cam, episode) if cam in ds.video_keys
                  else (ds.image(cam, start + t) for t in range(len(frames))))
        for t, img in enumerate(progress(stream, total=len(frames), desc=f"view {name}", unit="frame")):
            rec.set_time("frame_index", sequence=int(frames[t]))
            rec.set_time("timestamp", duration=float(seconds[t]))
            rec.log(f"cameras/{name}", rr.Image(np.asarray(img)))
        logged["cameras"].append(cam)
    logged["task"] = task
    return logged


def view_episode(root: str | os.PathLike[str], episode: int = 0, *, out: str | os.PathLike[str] | None = None,
                 serve: bool = False, web_port: int | None = None, grpc_port: int | None = None) -> dict[str, Any]:
    """Log one episode and write it to `out` (default `<dataset>_episode_<N>.rrd` beside the dataset), or
    serve it to the web viewer (`serve=True`: the servers run in this process until it exits; the CLI waits
    for Ctrl-C). Returns what was logged (`serving`: the gRPC address the viewer connects to)."""
    rr = _rerun()
    ds = open_dataset(root)
    if not 0 <= episode < ds.num_episodes:
        raise ValueError(f"{ds.root}: episode {episode} out of range (the dataset has {ds.num_episodes} episodes)")
    rec = rr.RecordingStream("chi0_data_view", recording_id=f"{ds.root.name}-episode-{episode}")
    if serve:
        uri = rec.serve_grpc(grpc_port=grpc_port)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
        logged = log_episode(ds, episode, rec)
        logged["serving"] = uri
        return logged
    target = Path(out) if out is not None else ds.root.parent / f"{ds.root.name}_episode_{episode}.rrd"
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    rec.save(str(tmp))
    logged = log_episode(ds, episode, rec)
    rec.flush()
    rec.disconnect()
    os.replace(tmp, target)  # a partial recording never replaces a good one
    logged["out"] = str(target)
    return logged
