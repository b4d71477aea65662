"""Small shared builders for policy tests (sizes chosen for a 1-thread CPU)."""

from __future__ import annotations

import torch

from chi0.policy import PolicyConfig

H, A, E = 16, 14, 4


def small_config(**kw) -> PolicyConfig:
    base = dict(state_dim=14, action_dim=A, env_state_dim=E, chunk_length=H, dim=48, depth=2, heads=4)
    base.update(kw)
    return PolicyConfig(**base)


def batch_of(ds, n: int) -> dict:
    return torch.utils.data.default_collate([ds[i] for i in range(n)])
