"""Synthetic multi-stage episodes whose progress is known exactly (tests, benchmarks, docs).

Each episode runs through S stages of random lengths. Within stage k at within-stage
progress u ∈ [0, 1) an "arm" traces the same arc in every stage (so the arm alone is
ambiguous across stages: the multi-valued problem the paper describes), while a few
"object" features record how many sub-goals are done. Observations are these features
plus Gaussian noise, so the progress k/S + u/S is a known function of the (noisy) state.
"""

from __future__ import annotations

import numpy as np

from chi0.advantage.stages import stage_index_from_boundaries
from chi0.advantage.table import EpisodeTable
from chi0.data.progress import stage_progress
from chi0.keys import STATE_KEY


def synthetic_episodes(n_episodes: int = 12, *, num_stages: int = 3, min_stage_len: int = 40,
                       max_stage_len: int = 120, state_dim: int = 8, noise: float = 0.05,
                       seed: int = 0) -> tuple[EpisodeTable, list[list[int]]]:
    """(table, boundaries per episode); the table's progress is the stage formula's ground truth."""
    if state_dim < 4:
        raise ValueError(f"state_dim must be >= 4, got {state_dim}")
    # The observation function is fixed (seeded apart from the episodes) so that data drawn with
    # different seeds, e.g. training and held-out episodes, share it.
    proj = np.random.default_rng(12345 + state_dim).normal(size=(4, state_dim)) / 2.0
    rng = np.random.default_rng(seed)
    states, progresses, stages, bounds_all = [], [], [], []
    for _ in range(n_episodes):
        lens = rng.integers(min_stage_len, max_stage_len + 1, size=num_stages)
        length = int(lens.sum())
        bounds = np.cumsum(lens)[:-1].astype(int).tolist()
        idx = stage_index_from_boundaries(length, bounds)
        prog = stage_progress(idx, num_stages)
        u = prog * num_stages - idx  # within-stage progress in [0, 1)
        arm = np.stack([np.cos(np.pi * u), np.sin(np.pi * u)], axis=1)
        done = np.stack([idx / max(num_stages - 1, 1), np.clip(idx + u - 0.5, 0, None) / num_stages], axis=1)
        base = np.concatenate([arm, done], axis=1) @ proj
        base[:, :2] += arm  # keep the ambiguous arm arc visible as raw features
        states.append((base + noise * rng.normal(size=base.shape)).astype(np.float32))
        progresses.append(prog)
        stages.append(idx)
        bounds_all.append(bounds)
    table = EpisodeTable(state=states, progress=progresses, stage_index=stages, num_stages=num_stages,
                         tasks=["synthetic task"] * n_episodes,
                         state_keys=(STATE_KEY,), progress_key="stage_formula")
    return table, bounds_all
