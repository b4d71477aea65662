"""Small, real, deterministic `Policy` implementations for dry runs, tests and benchmarks.

They are not stand-ins for a model: `ReplayPolicy` replays a fixed chunk sequence (exact, so
buffer outputs can be checked by hand) and `TrajectoryPolicy` answers the chunk of a reference
trajectory that starts at the observation's time step (what a perfect open-loop policy would say).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from chi0.policy.protocol import Indicator, Observation, PolicyMetadata

__all__ = ["ReplayPolicy", "TrajectoryPolicy"]


class ReplayPolicy:
    """Returns `chunks[0]`, `chunks[1]`, … on successive calls (cycling); records each call's arguments."""

    def __init__(self, chunks: Any, *, control_rate_hz: float = 50.0, state_dim: int | None = None) -> None:
        arr = np.asarray(chunks, dtype=np.float32)
        if arr.ndim != 3 or arr.shape[0] == 0:
            raise ValueError(f"ReplayPolicy: chunks must be [N, H, A] with N >= 1, got shape {arr.shape}")
        self.chunks = arr
        self.calls: list[dict[str, Any]] = []
        self._metadata = PolicyMetadata(
            action_dim=arr.shape[2], chunk_length=arr.shape[1], control_rate_hz=control_rate_hz,
            state_dim=state_dim, extra={"policy_type": "replay"},
        )

    @property
    def metadata(self) -> PolicyMetadata:
        return self._metadata

    def predict_chunk(self, observation: Observation, *, prefix: np.ndarray | None = None, delay: int = 0,
                      indicator: Indicator = None) -> np.ndarray:
        self.calls.append({"prefix": None if prefix is None else np.array(prefix), "delay": delay,
                           "indicator": indicator})
        return self.chunks[(len(self.calls) - 1) % self.chunks.shape[0]].copy()


class TrajectoryPolicy:
    """Chunk `trajectory[s : s + H]` (edge-padded), s = `observation[step_key]`, plus an optional
    per-chunk random offset of scale `chunk_noise` (seeded by s) modelling the chunk-to-chunk
    inconsistency of a learned policy — what makes chunk boundaries jump."""

    def __init__(self, trajectory: Any, chunk_length: int = 50, *, step_key: str = "step",
                 control_rate_hz: float = 50.0, chunk_noise: float = 0.0, seed: int = 0) -> None:
        self.chunk_noise = float(chunk_noise)
        self.seed = int(seed)
        traj = np.asarray(trajectory, dtype=np.float32)
        if traj.ndim != 2 or traj.shape[0] == 0:
            raise ValueError(f"TrajectoryPolicy: trajectory must be [T, A], got shape {traj.shape}")
        self.trajectory = traj
        self.step_key = step_key
        self._metadata = PolicyMetadata(action_dim=traj.shape[1], chunk_length=int(chunk_length),
                                        control_rate_hz=control_rate_hz, extra={"policy_type": "trajectory"})

    @property
    def metadata(self) -> PolicyMetadata:
        return self._metadata

    def predict_chunk(self, observation: Observation, *, prefix: np.ndarray | None = None, delay: int = 0,
                      indicator: Indicator = None) -> np.ndarray:
        if self.step_key not in observation:
            raise KeyError(f"observation: TrajectoryPolicy needs {self.step_key!r} (the current step)")
        s = int(np.asarray(observation[self.step_key]).reshape(-1)[0])
        idx = np.clip(np.arange(s, s + self._metadata.chunk_length), 0, self.trajectory.shape[0] - 1)
        chunk = self.trajectory[idx].copy()
        if self.chunk_noise:
            rng = np.random.default_rng([self.seed, s])
            chunk += (self.chunk_noise * rng.standard_normal(chunk.shape[1])).astype(np.float32)
        return chunk
