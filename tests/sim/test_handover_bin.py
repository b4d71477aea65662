"""handover_bin: the long-horizon rigid task (three cubes handed over and dropped in a bin)."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.sim import FAILURE_STATES, MILESTONES, NUM_STAGES, make_env
from chi0.sim.collect import CollectConfig, run_episode
from chi0.sim.mirror import mirror_episode
from chi0.sim.replay import replay_actions
from chi0.sim.stages import StageSegment, check_segments


def test_task_tables() -> None:
    for task in ("handover_bin", "handover_bin_mirrored"):
        assert sum(MILESTONES[task].values()) == 100
        assert NUM_STAGES[task] >= 4
        assert len(FAILURE_STATES[task]) >= 4
    env = make_env("handover_bin")
    obs, _ = env.reset(seed=0)
    assert obs["observation.environment_state"].shape == (21,)  # three cubes, pose each
    xy = obs["observation.environment_state"].reshape(3, 7)[:, :2]
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(3)
    assert gaps.min() > 0.08 and np.all(xy[:, 0] > 0)  # on the picker's side, apart
    # cubes at rest stay at rest (a wrong inertial frame once sent them sliding)
    hold = env.current_action()
    for _ in range(25):
        obs, *_ = env.step(hold)
    np.testing.assert_allclose(obs["observation.environment_state"].reshape(3, 7)[:, :2], xy, atol=1e-3)


def test_expert_bins_all_cubes_in_a_long_episode_and_the_mirror_replays() -> None:
    ep = run_episode(CollectConfig(task="handover_bin", seed=3, extra_steps_after_success=0), 0)
    info = ep["info"]
    assert info["success"] and info["score"] == 100
    assert info["seconds"] >= 20.0  # long horizon: >= 20 s of 50 Hz control
    segs = [StageSegment(**d) for d in info["stage_segments"]]
    check_segments(segs, len(ep["stage_index"]))
    assert [s.stage for s in segs] == list(range(NUM_STAGES["handover_bin"]))  # every stage, in order
    mirrored = mirror_episode({"action": ep["arrays"]["action"],
                               "initial_state": {k: np.asarray(info[f"sim_initial_{k}"]) for k in
                                                 ("qpos", "qvel", "ctrl")}}, "handover_bin")
    assert replay_actions("handover_bin_mirrored", mirrored["initial_state"], mirrored["action"])["success"]


@pytest.mark.parametrize("failure", ["carry_dropped", "second_cube_pushed"])
def test_expert_recovers_from_failure_states(failure: str) -> None:
    ep = run_episode(CollectConfig(task="handover_bin", seed=1, failure_state=failure), 0)
    assert ep["info"]["success"] and ep["info"]["sim_failure_state"] == failure


def test_all_failure_states_reset_reproducibly() -> None:
    for name in FAILURE_STATES["handover_bin"]:
        a = make_env("handover_bin").reset(seed=2, options={"failure_state": name})[0]
        b = make_env("handover_bin").reset(seed=2, options={"failure_state": name})[0]
        np.testing.assert_array_equal(a["observation.environment_state"], b["observation.environment_state"])
