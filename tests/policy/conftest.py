"""Fixtures for policy tests: a small policy briefly trained on the synthetic chunk task."""

from __future__ import annotations

import pytest
import torch

from chi0.policy import FlowMatchingPolicy
from chi0.policy.synthetic import SyntheticChunkDataset
from chi0.train import TrainConfig, fit

from .policy_helpers import E, H, small_config

torch.set_num_threads(1)  # the CI box has 2 cores shared by many test processes


@pytest.fixture(scope="session")
def adv_data() -> SyntheticChunkDataset:
    return SyntheticChunkDataset(32, chunk_length=H, env_dim=E, advantage=True, seed=1)


@pytest.fixture(scope="session")
def trained_adv(tmp_path_factory, adv_data) -> FlowMatchingPolicy:
    """Advantage-conditioned policy with training-time RTC, trained ~250 steps (a few seconds)."""
    torch.manual_seed(0)
    model = FlowMatchingPolicy(small_config(advantage_conditioned=True, train_rtc_max_delay=4), adv_data.stats())
    fit(model, adv_data, config=TrainConfig(steps=250, batch_size=32, lr=1e-3, warmup_steps=20, log_every=50,
                                            val_every=10_000, plot=False),
        out_dir=tmp_path_factory.mktemp("trained_adv"))
    return model.eval()
