"""What every merge shares whatever its format: the weights' check and the record of what a merge wrote.

Its own module so that the format writers (safetensors in `merge`, orbax in `orbax_io`) import it without
importing each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

DEFAULT_ACCUMULATE = "float64"


def normalize_weights(weights: Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    """Check `weights` (n of them, finite, ≥ 0, positive sum) and scale them to sum to 1."""
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.size != n:
        raise ValueError(f"weights: expected {n} values (one per candidate), got {w.size}")
    if not np.all(np.isfinite(w)):
        raise ValueError(f"weights: must be finite, got {w.tolist()}")
    if np.any(w < 0):
        raise ValueError(f"weights: must be ≥ 0, got {w.tolist()}")
    total = float(w.sum())
    if not total > 0:
        raise ValueError(f"weights: must not sum to zero, got {w.tolist()}")
    return w / total


@dataclass
class MergeResult:
    """What a merge wrote, for reports and summary lines."""

    out: Path
    format: str
    method: str
    alpha: list[float]
    accumulate: str = DEFAULT_ACCUMULATE
    workers: int = 1
    num_tensors: int = 0
    mixed_tensors: int = 0
    copied_tensors: int = 0
    bytes_written: int = 0
    seconds: float = 0.0
    files: list[str] = field(default_factory=list)
    copied_files: list[str] = field(default_factory=list)
    mixed_files: list[str] = field(default_factory=list)  # e.g. openpi assets/<id>/norm_stats.json

    def to_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items()}
