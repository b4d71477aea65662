"""Training pairs (oₜ, oₜ₊Δ) drawn inside one episode with a random span Δ (negative too).

A random span, rather than the labelling interval alone, keeps the estimator from
learning one fixed Δ (the paper's remark); half the pairs (by default) use any other
frame of the episode, as the reference does, the rest a span up to `max_delta` so that
the spans used at labelling time are seen often.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset, default_collate

from chi0.advantage.table import EpisodeTable


@dataclass(frozen=True)
class PairSampling:
    """How pairs are drawn."""

    max_delta: int = 100
    p_any: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_delta < 1:
            raise ValueError(f"max_delta must be >= 1, got {self.max_delta}")
        if not 0.0 <= self.p_any <= 1.0:
            raise ValueError(f"p_any must lie in [0, 1], got {self.p_any}")


def variant_target(variant: str, progress_a: float, progress_b: float, num_stages: int) -> float:
    """The regression target of a pair for a pairwise variant, in [−1, 1]."""
    diff = float(progress_b) - float(progress_a)
    if variant == "stage":
        return float(np.clip(num_stages * diff, -1.0, 1.0))
    return float(np.clip(diff, -1.0, 1.0))


class PairDataset(Dataset):
    """Map-style dataset of `length` pairs, all drawn up front from one generator seeded by `seed`.

    Item keys: `obs_a.state`, `obs_b.state` float32 [D], `obs_a.images.<cam>` uint8 [H, W, 3]
    (per camera), `stage` float32 (g = k/S of frame a), `target` float32 (the variant's
    target), `progress_a`, `progress_b` float32, `episode`, `frame_a`, `frame_b` int64.
    Drawing in bulk keeps item access to a few array look-ups (the training loop's cost is
    then the model, not the sampler).
    """

    def __init__(self, table: EpisodeTable, variant: str, length: int, sampling: PairSampling | None = None,
                 num_stages: int | None = None) -> None:
        if table.num_episodes == 0:
            raise ValueError("PairDataset: the table has no episodes")
        self.table = table
        self.variant = variant
        self.length = int(length)
        self.sampling = sampling or PairSampling()
        self.num_stages = int(num_stages or table.num_stages)
        lengths = np.asarray(table.lengths, dtype=np.int64)
        cum = np.concatenate([[0], np.cumsum(lengths)])
        rng = np.random.default_rng(self.sampling.seed)
        g = rng.integers(cum[-1], size=self.length)
        ep = np.searchsorted(cum, g, side="right") - 1
        t = g - cum[ep]
        n = lengths[ep]
        lo = np.maximum(0, t - self.sampling.max_delta)
        hi = np.minimum(n - 1, t + self.sampling.max_delta)
        near = lo + np.floor(rng.random(self.length) * (hi - lo + 1)).astype(np.int64)
        anywhere = np.floor(rng.random(self.length) * n).astype(np.int64)
        u = np.where(rng.random(self.length) < self.sampling.p_any, anywhere, near)
        u = np.minimum(u, n - 1)
        self._ep, self._a, self._b = ep, t, u
        self._ga, self._gb = cum[ep] + t, cum[ep] + u
        progress = np.concatenate(table.progress).astype(np.float64)
        stages = np.concatenate([table.stages(i) for i in range(table.num_episodes)])
        pa, pb = progress[self._ga], progress[self._gb]
        diff = pb - pa
        scale = self.num_stages if variant == "stage" else 1.0
        self._state = torch.from_numpy(np.concatenate(table.state).astype(np.float32))
        self._images = ({cam: torch.from_numpy(np.concatenate([im[cam] for im in table.images]))
                         for cam in table.images[0]} if table.images else {})
        self._target = torch.from_numpy(np.clip(scale * diff, -1.0, 1.0).astype(np.float32))
        self._stage = torch.from_numpy((stages[self._ga] / self.num_stages).astype(np.float32))
        self._pa = torch.from_numpy(pa.astype(np.float32))
        self._pb = torch.from_numpy(pb.astype(np.float32))
        self._episode = torch.from_numpy(np.asarray(table.episode_index, dtype=np.int64)[ep])
        self._fa, self._fb = torch.from_numpy(t), torch.from_numpy(u)

    def __len__(self) -> int:
        return self.length

    def draw(self, i: int) -> tuple[int, int, int]:
        """(episode row, frame a, frame b) of item i; a and b always lie in the same episode."""
        return int(self._ep[i]), int(self._a[i]), int(self._b[i])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self.batch([i], squeeze=True)

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """A whole batch at once (torch's DataLoader calls this); pair it with `collate_pairs`."""
        return self.batch(indices)

    def batch(self, indices: list[int], *, squeeze: bool = False) -> dict[str, torch.Tensor]:
        """Items `indices` as one dict of stacked tensors (one item, unstacked, with `squeeze`)."""
        i = torch.as_tensor(indices, dtype=torch.int64)
        if squeeze:
            i = i[0]
        ga, gb = torch.from_numpy(self._ga)[i], torch.from_numpy(self._gb)[i]
        item = {
            "obs_a.state": self._state[ga],
            "obs_b.state": self._state[gb],
            "stage": self._stage[i],
            "target": self._target[i],
            "progress_a": self._pa[i],
            "progress_b": self._pb[i],
            "episode": self._episode[i],
            "frame_a": self._fa[i],
            "frame_b": self._fb[i],
        }
        for cam, frames in self._images.items():
            item[f"obs_a.images.{cam}"] = frames[ga]
            item[f"obs_b.images.{cam}"] = frames[gb]
        return item


def collate_pairs(data: dict[str, torch.Tensor] | list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Collate for `PairDataset`: batches from `__getitems__` pass through, lists of items are stacked."""
    if isinstance(data, dict):
        return data
    return default_collate(data)
