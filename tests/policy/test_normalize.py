"""Normalisation inside the model: modes, the scale floor, round trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from chi0.policy.normalize import Normalizer

STATS = {"mean": np.array([1.0, 0.0, 2.0]), "std": np.array([2.0, 1e-4, 0.0]),
         "q01": np.array([-1.0, -1.0, 2.0]), "q99": np.array([3.0, 1.0, 2.0]),
         "min": np.array([-2.0, -1.0, 2.0]), "max": np.array([4.0, 1.0, 2.0])}


@pytest.mark.parametrize("mode", ["mean_std", "quantile", "min_max", "identity"])
def test_round_trip(mode):
    n = Normalizer(3, mode, min_scale=1e-2)
    n.load_stats(STATS, "x")
    x = torch.randn(5, 3)
    torch.testing.assert_close(n.unnormalize(n.normalize(x)), x)


def test_scales_follow_the_mode_and_are_floored():
    n = Normalizer(3, "mean_std", min_scale=1e-2)
    n.load_stats(STATS, "x")
    y = n.normalize(torch.tensor([[3.0, 0.001, 5.0]]))
    # dim 0: (3-1)/2; dim 1: std 1e-4 floored to 1e-2; dim 2: zero spread -> unscaled
    torch.testing.assert_close(y, torch.tensor([[1.0, 0.1, 3.0]]))
    q = Normalizer(3, "quantile")
    q.load_stats(STATS, "x")
    torch.testing.assert_close(q.normalize(torch.tensor([[3.0, -1.0, 2.0]])), torch.tensor([[1.0, -1.0, 0.0]]))


def test_missing_or_misshapen_stats_name_the_key():
    with pytest.raises(KeyError, match="q99"):
        Normalizer(3, "quantile").load_stats({"q01": np.zeros(3)}, "action")
    with pytest.raises(ValueError, match=r"action/mean.*3"):
        Normalizer(3).load_stats({"mean": np.zeros(4), "std": np.ones(3)}, "action")
