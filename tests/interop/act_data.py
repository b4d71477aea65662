"""Small state-only datasets (chi0's writer) for ACT candidates whose normalisation statistics differ.

Each dataset is a smooth 14-D dual-arm trajectory family; `scale`/`offset` move its state and action
distribution, so candidates trained on different ones carry different mean/std/min/max/quantiles, and the
α-mixture statistics of a merge are distinguishable from any one candidate's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DIM = 14


def write_act_dataset(root: Path, *, scale: float = 1.0, offset: float = 0.0, episodes: int = 4, length: int = 30,
                      seed: int = 0) -> Path:
    from chi0.data import create_dataset

    vec = {"dtype": "float32", "shape": [DIM], "names": None}
    writer = create_dataset(root, fps=10, features={"observation.state": vec, "observation.environment_state": vec,
                                                    "action": vec})
    rng = np.random.default_rng(seed)
    j = np.arange(DIM)
    for _ in range(episodes):
        phase = rng.uniform(0, 2 * np.pi, DIM)
        for t in range(length):
            s = offset + scale * np.sin(0.2 * t + phase + j / 7)
            env = offset + scale * np.cos(0.1 * t + phase)
            a = offset + scale * np.sin(0.2 * (t + 1) + phase + j / 7)  # the next state: learnable
            writer.add_frame({"observation.state": s.astype(np.float32),
                              "observation.environment_state": env.astype(np.float32),
                              "action": a.astype(np.float32), "task": "follow the trajectory"})
        writer.save_episode()
    writer.finalize()
    return root
