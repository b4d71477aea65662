"""Stage annotation: boundaries per episode -> per-frame stage index and progress ground truth.

People annotate long tasks by watching the video and noting when each sub-goal begins,
in frames or seconds, in a spreadsheet (CSV) or a JSON file. This module reads those
files, checks them against the dataset (inside the episode, strictly increasing, the
stated number of stages) and turns them into the columns the estimator trains on:

- `stage_index` k ∈ {0..S-1};
- `stage_progress_gt` = k/S + (1/S)·pos_in_stage/stage_len (the paper's formula);
- `progress_gt` = frame_index/(T-1), plain time progress (what a method without stage
  annotations would have).

A boundary is the first frame of stages 1..S-1, so an episode with S stages has S-1
boundaries; stage 0 always starts at frame 0.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from chi0.advantage.table import ANNOTATION_FILE
from chi0.data import open_dataset, with_columns
from chi0.data.progress import STAGE_COLUMNS, stage_column_specs, stage_progress, time_progress
from chi0.data.tools import check_destination
from chi0.utils import write_result

Unit = Literal["frames", "seconds"]


@dataclass(frozen=True)
class StageBoundaries:
    """Boundaries for every annotated episode: episode index -> S-1 stage start frames."""

    num_stages: int
    episodes: dict[int, list[int]]

    def for_episode(self, episode: int) -> list[int]:
        if episode not in self.episodes:
            raise KeyError(f"episode {episode}: no stage boundaries given (annotated: {sorted(self.episodes)})")
        return self.episodes[episode]


def stage_index_from_boundaries(length: int, boundaries: Sequence[int]) -> np.ndarray:
    """Per-frame stage index (int64 [T]) from the start frames of stages 1..S-1."""
    t = np.arange(length)
    return np.searchsorted(np.asarray(boundaries, dtype=np.int64), t, side="right").astype(np.int64)


def episode_stage_columns(length: int, boundaries: Sequence[int], num_stages: int) -> dict[str, np.ndarray]:
    """The three stage columns of one episode."""
    idx = stage_index_from_boundaries(length, boundaries)
    return {
        "stage_index": idx,
        "stage_progress_gt": stage_progress(idx, num_stages),
        "progress_gt": time_progress(length),
    }


# ----------------------------------------------------------------------------- reading files


def _to_frames(value: Any, unit: Unit, fps: float, where: str) -> int:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: boundary {value!r} is not a number") from None
    if not np.isfinite(x):
        raise ValueError(f"{where}: boundary {value!r} is not finite")
    if unit == "seconds":
        return round(x * fps)
    if abs(x - round(x)) > 1e-6:
        raise ValueError(f"{where}: boundary {value!r} is not a whole frame number (use --unit seconds?)")
    return round(x)


def _read_json_boundaries(path: Path) -> tuple[dict[str, list[Any]], int | None, str | None]:
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    num_stages = unit = None
    if isinstance(obj, list):  # [{"episode_index": 0, "boundaries": [...]}, ...]
        episodes = {}
        for i, row in enumerate(obj):
            if not isinstance(row, Mapping) or "episode_index" not in row or "boundaries" not in row:
                raise ValueError(f"{path}: item {i} must be an object with 'episode_index' and 'boundaries'")
            episodes[str(row["episode_index"])] = row["boundaries"]
        return episodes, None, None
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path}: expected a JSON object or list, got {type(obj).__name__}")
    if "episodes" in obj:
        num_stages = obj.get("num_stages")
        unit = obj.get("unit")
        episodes = obj["episodes"]
        if not isinstance(episodes, Mapping):
            raise ValueError(f"{path}: 'episodes' must map episode index -> list of boundaries")
    else:
        episodes = obj
    out = {}
    for key, value in episodes.items():
        if not isinstance(value, list):
            raise ValueError(f"{path}: episode {key}: boundaries must be a list, got {type(value).__name__}")
        out[str(key)] = value
    return out, num_stages, unit


def _read_csv_boundaries(path: Path) -> dict[str, list[Any]]:
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        fields = [f.strip() for f in (reader.fieldnames or [])]
        if "episode_index" not in fields:
            raise ValueError(f"{path}: CSV needs a header with an 'episode_index' column, got {fields}")
        rows = [{(k or "").strip(): (v or "").strip() for k, v in row.items()} for row in reader]
    episodes: dict[str, list[Any]] = {}
    if "start" in fields:  # long format: one row per stage, episode_index,stage_index,start[,end]
        if "stage_index" not in fields:
            raise ValueError(f"{path}: long CSV format needs 'stage_index' beside 'start'")
        per_ep: dict[str, dict[int, str]] = {}
        for n, row in enumerate(rows, start=2):
            ep = row["episode_index"]
            try:
                k = int(row["stage_index"])
            except ValueError:
                raise ValueError(f"{path}: line {n}: stage_index {row['stage_index']!r} is not an integer") from None
            if k in per_ep.setdefault(ep, {}):
                raise ValueError(f"{path}: line {n}: episode {ep} stage {k} given twice")
            per_ep[ep][k] = row["start"]
        for ep, stages in per_ep.items():
            ks = sorted(stages)
            if ks != list(range(len(ks))):
                raise ValueError(f"{path}: episode {ep}: stage indices must be 0..{len(ks) - 1}, got {ks}")
            if float(stages[0]) != 0.0:
                raise ValueError(f"{path}: episode {ep}: stage 0 must start at 0, got {stages[0]}")
            episodes[ep] = [stages[k] for k in ks[1:]]
        return episodes
    others = [f for f in fields if f != "episode_index"]  # wide format: episode_index,b1,b2,...
    for n, row in enumerate(rows, start=2):
        ep = row["episode_index"]
        if ep in episodes:
            raise ValueError(f"{path}: line {n}: episode {ep} given twice")
        values = [row[f] for f in others]
        while values and values[-1] == "":
            values.pop()
        if "" in values:
            raise ValueError(f"{path}: line {n}: episode {ep} has an empty boundary cell")
        episodes[ep] = values
    return episodes


def read_boundaries(path: str | os.PathLike[str], *, episode_lengths: Sequence[int], fps: float,
                    num_stages: int | None = None, unit: Unit | None = None) -> StageBoundaries:
    """Read and validate a boundaries file (CSV or JSON, frames or seconds) against a dataset.

    Every episode of the dataset must be annotated, each with `num_stages - 1` boundaries
    that are strictly increasing and lie strictly inside the episode (1 <= b <= T-1), so
    every stage has at least one frame. `num_stages` may come from the file (JSON) or be
    inferred when all episodes agree. Errors name the file, episode and value.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: boundaries file not found")
    file_stages = file_unit = None
    if path.suffix.lower() == ".json":
        raw, file_stages, file_unit = _read_json_boundaries(path)
    elif path.suffix.lower() in (".csv", ".tsv", ".txt"):
        raw = _read_csv_boundaries(path)
    else:
        raise ValueError(f"{path}: boundaries file must end in .json or .csv")
    unit = unit or file_unit or "frames"
    if unit not in ("frames", "seconds"):
        raise ValueError(f"{path}: unit must be 'frames' or 'seconds', got {unit!r}")
    if num_stages is not None and file_stages is not None and int(file_stages) != num_stages:
        raise ValueError(f"{path}: file says num_stages={file_stages} but {num_stages} was asked for")
    num_stages = num_stages if num_stages is not None else (int(file_stages) if file_stages is not None else None)
    episodes: dict[int, list[int]] = {}
    for key, values in raw.items():
        try:
            ep = int(key)
        except ValueError:
            raise ValueError(f"{path}: episode index {key!r} is not an integer") from None
        if not 0 <= ep < len(episode_lengths):
            raise ValueError(f"{path}: episode {ep} does not exist (dataset has {len(episode_lengths)} episodes)")
        episodes[ep] = [_to_frames(v, unit, fps, f"{path}: episode {ep}") for v in values]
    if num_stages is None:
        counts = {len(b) for b in episodes.values()}
        if len(counts) != 1:
            raise ValueError(f"{path}: episodes have different numbers of boundaries {sorted(counts)}; "
                             "state the number of stages (--num-stages)")
        num_stages = counts.pop() + 1
    if num_stages < 1:
        raise ValueError(f"{path}: num_stages must be >= 1, got {num_stages}")
    for ep, bounds in sorted(episodes.items()):
        validate_boundaries(bounds, episode_lengths[ep], num_stages, where=f"{path}: episode {ep}")
    missing = [e for e in range(len(episode_lengths)) if e not in episodes]
    if missing:
        raise ValueError(f"{path}: episodes {missing[:10]} have no boundaries (every episode needs them)")
    return StageBoundaries(num_stages=num_stages, episodes=episodes)


def validate_boundaries(bounds: Sequence[int], length: int, num_stages: int, *, where: str = "") -> None:
    """Raise ValueError unless `bounds` are S-1 strictly increasing frames inside [1, T-1]."""
    prefix = f"{where}: " if where else ""
    if len(bounds) != num_stages - 1:
        raise ValueError(f"{prefix}expected {num_stages - 1} boundaries for {num_stages} stages, got {len(bounds)}")
    for i, b in enumerate(bounds):
        if not 1 <= b <= length - 1:
            raise ValueError(f"{prefix}boundary {b} is outside the episode (must be in 1..{length - 1}, "
                             f"episode has {length} frames)")
        if i and b <= bounds[i - 1]:
            raise ValueError(f"{prefix}boundaries must increase, but {b} follows {bounds[i - 1]}")


# ----------------------------------------------------------------------------- dataset job


def annotate_dataset(root: str | os.PathLike[str], boundaries: str | os.PathLike[str],
                     out: str | os.PathLike[str] | None = None, *, num_stages: int | None = None,
                     unit: Unit | None = None, in_place: bool = False, overwrite: bool = False) -> dict[str, Any]:
    """Write a copy of the dataset at `root` plus the stage columns (or replace it, `in_place`).

    Returns the job's result dict (also written to `<out>/meta/chi0_stage_annotation.json`,
    which records `num_stages` for later jobs).
    """
    check_destination(out, in_place)
    root = Path(root)
    ds = open_dataset(root)
    lengths = list(ds.episode_lengths)
    sb = read_boundaries(boundaries, episode_lengths=lengths, fps=float(ds.fps), num_stages=num_stages, unit=unit)
    per_ep = [episode_stage_columns(n, sb.for_episode(e), sb.num_stages) for e, n in enumerate(lengths)]
    specs = stage_column_specs()
    columns = {name: (specs[name], [cols[name] for cols in per_ep]) for name in STAGE_COLUMNS}
    out_path = with_columns(root, out, columns, in_place=in_place, overwrite=overwrite)
    stage_frames = np.bincount(np.concatenate([c["stage_index"] for c in per_ep]), minlength=sb.num_stages)
    result = {"dataset": str(root), "out": str(out_path), "num_stages": sb.num_stages,
              "episodes": len(lengths), "frames": int(sum(lengths)), "frames_per_stage": stage_frames.tolist()}
    write_result(out_path / "meta" / ANNOTATION_FILE, "advantage.annotate", result)
    return result
