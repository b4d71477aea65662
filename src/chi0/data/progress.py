"""Per-frame progress labels of an episode: the stage formula and plain time progress.

The simulator writes these columns when it records a demonstration, `chi0 advantage annotate`
writes them from a boundaries file, and the Stage Advantage estimator regresses differences
of them. One formula for all three keeps the labels a policy is trained on identical to the
ones its estimator learned, so it lives here, in the data layer both sides stand on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["STAGE_COLUMNS", "progress_labels", "stage_column_specs", "stage_progress", "time_progress"]

STAGE_COLUMNS = ("stage_index", "stage_progress_gt", "progress_gt")


def stage_column_specs() -> dict[str, dict[str, Any]]:
    """LeRobot feature specs of the stage columns (scalars are shape [1])."""
    return {
        "stage_index": {"dtype": "int64", "shape": [1], "names": None},
        "stage_progress_gt": {"dtype": "float32", "shape": [1], "names": None},
        "progress_gt": {"dtype": "float32", "shape": [1], "names": None},
    }


def stage_progress(stage_index: np.ndarray, num_stages: int) -> np.ndarray:
    """k/S + (1/S)·pos_in_stage/stage_len per frame (float32 [T]) from a per-frame stage index.

    pos_in_stage counts from the first frame of each contiguous run of one stage and stage_len is
    the run's length, so the value rises linearly within a stage; a drop back to an earlier stage
    (a failed grasp) starts a new run, so the label falls with it.
    """
    stage_index = np.asarray(stage_index, dtype=np.int64).reshape(-1)
    out = np.zeros(stage_index.shape[0], dtype=np.float64)
    if stage_index.size == 0:
        return out.astype(np.float32)
    if stage_index.min() < 0 or stage_index.max() >= num_stages:
        raise ValueError(f"stage_index must lie in [0, {num_stages - 1}], got values "
                         f"{int(stage_index.min())}..{int(stage_index.max())}")
    change = np.flatnonzero(np.diff(stage_index)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [stage_index.size]])
    for s, e in zip(starts, ends):
        k = int(stage_index[s])
        n = e - s
        out[s:e] = k / num_stages + (np.arange(n) / n) / num_stages
    return out.astype(np.float32)


def time_progress(length: int) -> np.ndarray:
    """frame_index/(T-1) (float32 [T]); 0 for a one-frame episode."""
    if length <= 1:
        return np.zeros(length, dtype=np.float32)
    return (np.arange(length, dtype=np.float64) / (length - 1)).astype(np.float32)


def progress_labels(stages: np.ndarray, num_stages: int) -> tuple[np.ndarray, np.ndarray]:
    """(stage_progress_gt, progress_gt) of one episode from its per-frame stage index."""
    stages = np.asarray(stages, dtype=np.int64).reshape(-1)
    return stage_progress(stages, num_stages), time_progress(len(stages))
