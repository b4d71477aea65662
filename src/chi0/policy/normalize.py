"""Normalisation inside the model, from statistics stored with the checkpoint.

The stats are buffers that are *not* part of `model.safetensors` (persistent=False):
they live in `stats.safetensors` so Model Arithmetic can mix them with the same
weights as the parameters, and a dataset's raw values can go straight into the model.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from chi0.keys import ACTION_KEY, STATE_KEY

STAT_NAMES = ("mean", "std", "min", "max", "q01", "q99")
_EPS = 1e-6


def _as_tensor(x: np.ndarray | torch.Tensor | float, dim: int, key: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x, dtype=np.float32) if not isinstance(x, torch.Tensor) else x,
                        dtype=torch.float32).reshape(-1)
    if t.numel() == 1 and dim > 1:
        t = t.expand(dim).clone()
    if t.numel() != dim:
        raise ValueError(f"stats {key}: expected {dim} values, got shape {tuple(t.shape)}")
    return t


def unit_stats(dim: int, keys: tuple[str, ...] = (STATE_KEY, ACTION_KEY)) -> dict[str, dict[str, np.ndarray]]:
    """Stats under which every mode maps [-1, 1] to itself (mean 0, std 1, range ±1): what an untrained
    policy carries when there is no dataset to measure, in speed benchmarks and tests."""
    ones = np.ones(dim, np.float32)
    one = {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones, "q01": -ones, "q99": ones}
    return {key: {name: value.copy() for name, value in one.items()} for key in keys}


class Normalizer(nn.Module):
    """Maps one feature of width `dim` to a normalised space and back.

    Modes: "mean_std" (x-mean)/std, "quantile" q01..q99 -> [-1, 1] (π0.5 style),
    "min_max" min..max -> [-1, 1], "identity". Dimensions with zero spread are left
    unscaled, and every scale is at least `min_scale`, so near-constant dimensions
    cannot blow small deviations up.
    """

    def __init__(self, dim: int, mode: str = "mean_std", min_scale: float = _EPS) -> None:
        super().__init__()
        self.dim = dim
        self.mode = mode
        self.min_scale = float(min_scale)
        for name in STAT_NAMES:
            init = {"std": torch.ones(dim), "max": torch.ones(dim), "q99": torch.ones(dim),
                    "min": -torch.ones(dim), "q01": -torch.ones(dim)}.get(name, torch.zeros(dim))
            self.register_buffer(name, init, persistent=False)

    def load_stats(self, stats: Mapping[str, np.ndarray | torch.Tensor], key: str) -> None:
        """Copy the stats this mode needs (others are optional) from `{stat: array}`."""
        needed = {"mean_std": ("mean", "std"), "quantile": ("q01", "q99"), "min_max": ("min", "max"),
                  "identity": ()}[self.mode]
        for name in needed:
            if name not in stats:
                raise KeyError(f"stats for {key!r}: missing {name!r} (norm_mode={self.mode!r} needs {needed})")
        for name in STAT_NAMES:
            if name in stats:
                getattr(self, name).copy_(_as_tensor(stats[name], self.dim, f"{key}/{name}"))

    def stats(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name).detach().clone() for name in STAT_NAMES}

    def _center_scale(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.mode == "mean_std":
            center, scale = self.mean, self.std
        elif self.mode == "quantile":
            center, scale = (self.q99 + self.q01) / 2, (self.q99 - self.q01) / 2
        elif self.mode == "min_max":
            center, scale = (self.max + self.min) / 2, (self.max - self.min) / 2
        else:
            return torch.zeros_like(self.mean), torch.ones_like(self.mean)
        scale = torch.where(scale.abs() < _EPS, torch.ones_like(scale), scale.clamp_min(self.min_scale))
        return center, scale

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        center, scale = self._center_scale()
        return (x - center.to(x.dtype)) / scale.to(x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        center, scale = self._center_scale()
        return x * scale.to(x.dtype) + center.to(x.dtype)
