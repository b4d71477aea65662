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


def test_expert_rollouts_with_operators_match_sim_collect() -> None:
    """Same operator per episode, same seeding, same time limit as `sim collect --operators`."""
    from chi0.sim.collect import CollectConfig, run_episode

    mix = "better:0.5,worse:0.5"
    res = expert_rollouts("transfer_cube", [0, 1, 2, 3], num_workers=2, operators=mix)
    assert [r.operator for r in res] == ["better", "worse", "better", "worse"]
    for r in res:
        ep = run_episode(CollectConfig(task="transfer_cube", episodes=4, operators=mix, seed=0,
                                       extra_steps_after_success=0), r.episode)["info"]
        assert (r.success, r.score, r.retries, r.steps) == (ep["success"], ep["score"], ep["retries"],
                                                            round(ep["seconds"] * 50))
        assert r.operator == ep["operator"] and r.operator_log == {k: ep[k] for k in r.operator_log}
        assert set(r.operator_log) >= {"operator", "operator_speed", "operator_drops", "operator_pauses"}
    worse = [r for r in res if r.operator == "worse"]
    assert all(r.operator_log["operator_speed"] < 0.75 for r in worse)  # the worse profile's pace
    assert expert_rollouts("transfer_cube", [0], num_workers=0)[0].operator is None
    with pytest.raises(KeyError, match="unknown profile 'best'"):
        expert_rollouts("transfer_cube", [0], num_workers=0, operators="best:1")
