"""Deploy-test fixtures: a tiny real flow-matching checkpoint (untrained weights, real code path)."""

from __future__ import annotations

from pathlib import Path

import pytest

STATE_DIM = ACTION_DIM = 14
CHUNK = 10


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from chi0.policy import FlowMatchingPolicy, PolicyConfig, save_checkpoint, unit_stats

    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = PolicyConfig(state_dim=STATE_DIM, action_dim=ACTION_DIM, chunk_length=CHUNK, dim=32, depth=1, heads=2,
                       num_steps=2)
    stats = unit_stats(STATE_DIM)
    folder = tmp_path_factory.mktemp("ckpt") / "tiny"
    save_checkpoint(FlowMatchingPolicy(cfg, stats=stats), folder)
    return folder

