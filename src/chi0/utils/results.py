"""Machine-readable job results: every job writes one JSON next to its output."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from chi0 import __version__
from chi0.utils.atomic import atomic_write_text


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return _to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _to_jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None  # JSON has no NaN/inf; null is what readers can parse
    if hasattr(obj, "tolist") and callable(obj.tolist):  # torch tensors without importing torch
        return _to_jsonable(obj.tolist())
    return obj


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int = 2) -> Path:
    """Write `obj` as JSON atomically, converting numpy/torch/Path values."""
    path = Path(path)
    atomic_write_text(path, json.dumps(_to_jsonable(obj), indent=indent, sort_keys=False) + "\n")
    return path


def read_json(path: str | os.PathLike[str]) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def write_result(path: str | os.PathLike[str], job: str, result: dict[str, Any]) -> Path:
    """Write a job's result file with the fields every result shares (job, time, version)."""
    payload = {"job": job, "chi0_version": __version__, "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    payload.update(result)
    return write_json(path, payload)


def summary_line(job: str, **figures: Any) -> str:
    """The one line a job prints at its end: `job: k=v, k=v`."""
    parts = []
    for key, value in figures.items():
        if isinstance(value, float):
            parts.append(f"{key}={value:.4g}")
        else:
            parts.append(f"{key}={value}")
    return f"{job}: " + ", ".join(parts)
