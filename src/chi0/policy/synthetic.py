"""A small in-memory dataset in exactly the `ChunkDataset` item format, for tests and benchmarks.

The toy task is learnable but not trivial: the chunk moves the arm from the current
state towards a goal read from `observation.environment_state` (and, with cameras, a
brightness cue); with `advantage=True` half the episodes are "negative" and move away
from the goal instead, so an indicator-conditioned policy must use the indicator.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.utils.data import Dataset

from chi0.keys import ACTION_KEY, ACTION_PAD_KEY, ENV_KEY, INDICATOR_KEY, STATE_KEY


class SyntheticChunkDataset(Dataset):
    """`num_items` items with `observation.state [S]`, `observation.environment_state [E]`,
    optional `observation.images.<cam> [3, H, W]`, `action [H, A]`, `action_is_pad [H]`, `task`, indices,
    and `advantage_indicator` (bool [1]) when `advantage`."""

    def __init__(self, num_items: int = 64, *, state_dim: int = 14, action_dim: int = 14, env_dim: int = 4,
                 chunk_length: int = 16, cameras: tuple[str, ...] = (), image_hw: tuple[int, int] = (24, 32),
                 advantage: bool = False, tasks: tuple[str, ...] = ("reach the goal",), seed: int = 0,
                 pad_last: int = 2) -> None:
        g = torch.Generator().manual_seed(seed)
        self.n, self.h, self.a = num_items, chunk_length, action_dim
        self.cameras = tuple(cameras)
        self.tasks = tasks
        self.state = torch.randn(num_items, state_dim, generator=g) * 0.5 + 0.2
        self.env = torch.randn(num_items, env_dim, generator=g)
        goal = torch.zeros(num_items, action_dim)
        reps = (action_dim + env_dim - 1) // env_dim
        goal[:] = self.env.repeat(1, reps)[:, :action_dim]
        self.positive = torch.rand(num_items, generator=g) < 0.5 if advantage else torch.ones(num_items).bool()
        self.advantage = advantage
        ramp = torch.linspace(1.0 / chunk_length, 1.0, chunk_length)[None, :, None]
        start = self.state[:, None, :action_dim]
        direction = torch.where(self.positive[:, None, None], goal[:, None], -goal[:, None])
        self.action = (start + ramp * (direction - start)).float()
        self.pad = torch.zeros(num_items, chunk_length, dtype=torch.bool)
        if pad_last > 0:  # every 4th item ends near an episode end, as ChunkDataset flags it
            self.pad[::4, -pad_last:] = True
            self.action[::4, -pad_last:] = self.action[::4, -pad_last - 1 : -pad_last]
        self.images = {}
        for i, cam in enumerate(self.cameras):
            base = torch.rand(num_items, 3, *image_hw, generator=g) * 0.2
            base += (torch.sigmoid(self.env[:, i % env_dim]) * 0.8)[:, None, None, None]
            self.images[cam] = base.clamp(0, 1)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, Any]:
        item: dict[str, Any] = {
            STATE_KEY: self.state[i].clone(),
            ENV_KEY: self.env[i].clone(),
            ACTION_KEY: self.action[i].clone(),
            ACTION_PAD_KEY: self.pad[i].clone(),
            "task": self.tasks[i % len(self.tasks)],
            "task_index": torch.tensor(i % len(self.tasks)),
            "episode_index": torch.tensor(i // 8),
            "frame_index": torch.tensor(i % 8),
            "index": torch.tensor(i),
        }
        for cam, imgs in self.images.items():
            item[cam] = imgs[i].clone()
        if self.advantage:
            item[INDICATOR_KEY] = self.positive[i : i + 1].clone()
        return item

    def stats(self) -> dict[str, dict[str, torch.Tensor]]:
        """Per-feature mean/std/min/max/q01/q99 in the `compute_stats` layout."""
        def st(x: torch.Tensor) -> dict[str, torch.Tensor]:
            x = x.reshape(-1, x.shape[-1])
            return {"mean": x.mean(0), "std": x.std(0), "min": x.min(0).values, "max": x.max(0).values,
                    "q01": x.quantile(0.01, dim=0), "q99": x.quantile(0.99, dim=0)}
        return {STATE_KEY: st(self.state), ENV_KEY: st(self.env),
                ACTION_KEY: st(self.action)}
