"""Parallel rollouts: batched callable interface, seed order, same results as in-process."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.sim import TASK_PROMPTS
from chi0.sim.vector import expert_rollouts, rollout


def _hold(obs: dict[str, np.ndarray], slots: np.ndarray) -> np.ndarray:
    assert obs["task"] == [TASK_PROMPTS["transfer_cube"]] * len(slots)
    a = obs["observation.state"].copy()
    a[:, [6, 13]] = np.clip(a[:, [6, 13]], 0, 1)
    return a


def test_rollout_parallel_matches_in_process() -> None:
    starts = []
    seeds = [3, 4, 5]
    par = rollout("transfer_cube", _hold, seeds, num_workers=2, max_steps=12,
                  on_episode_start=lambda slot, ep: starts.append(ep))
    loc = rollout("transfer_cube", _hold, seeds, num_workers=0, max_steps=12)
    assert [r.seed for r in par] == seeds and sorted(starts) == [0, 1, 2]
    assert [(r.success, r.steps) for r in par] == [(r.success, r.steps) for r in loc] == [(False, 12)] * 3
    with pytest.raises(ValueError, match="act_fn returned shape"):
        rollout("transfer_cube", lambda o, s: np.zeros((1, 3)), [0], num_workers=0, max_steps=3)


def test_expert_rollouts_in_process() -> None:
    res = expert_rollouts("transfer_cube", [0, 1], num_workers=0)
    assert [r.episode for r in res] == [0, 1] and all(r.success for r in res)
