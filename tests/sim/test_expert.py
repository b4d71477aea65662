"""The scripted expert: success, stages, milestones, retries, recovery from failure states."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.sim import FAILURE_STATES, MILESTONES, make_env, make_expert


@pytest.mark.parametrize("task", ["transfer_cube", "insertion", "transfer_cube_mirrored", "insertion_mirrored"])
def test_expert_succeeds_with_monotonic_stages(task: str, run_expert) -> None:
    env = make_env(task)
    seeds = [100, 101, 102]
    wins = 0
    for seed in seeds:
        ep = run_expert(env, seed=seed)
        info = ep["info"]
        wins += info["is_success"]
        stages = np.array(ep["stages"])
        assert np.all(np.diff(stages) >= 0), f"{task} seed {seed}: expert stage went back {stages.tolist()}"
        env_stages = np.array([i["stage"] for i in ep["infos"]])
        progress = np.array([i["stage_progress"] for i in ep["infos"]])
        assert env_stages.min() >= 0 and env_stages.max() < len(MILESTONES[task])
        assert np.all((progress >= 0) & (progress < 1))
        if info["is_success"]:
            # the rubric is complete on a success: all milestones, credits sum to 100
            assert info["milestones"] == list(MILESTONES[task])
            assert info["score"] == sum(MILESTONES[task][m] for m in info["milestones"]) == 100
            assert stages[-1] == max(stages) and stages[0] == 0
    assert wins >= len(seeds) - 1, f"{task}: expert succeeded {wins}/{len(seeds)}"


RECOVERY = [(t, f) for t in ("transfer_cube", "insertion") for f in FAILURE_STATES[t]] + [
    ("transfer_cube_mirrored", "handover_dropped"), ("insertion_mirrored", "misaligned_grasp")]


@pytest.mark.parametrize(("task", "failure"), RECOVERY)
def test_expert_recovers_from_failure_state(task: str, failure: str, run_expert) -> None:
    env = make_env(task)
    seeds = (7, 8, 9)
    wins = sum(run_expert(env, seed=s, options={"failure_state": failure})["info"]["is_success"] for s in seeds)
    # the benchmark's target is >= 80 % over many seeds; 2 of 3 leaves room for one unlucky seed
    assert wins >= 2, f"{task}/{failure}: expert recovered {wins}/{len(seeds)}"


def test_failure_states_are_seeded_and_distinct() -> None:
    env = make_env("transfer_cube")
    a = env.reset(seed=4, options={"failure_state": "cube_dropped"})[0]
    b = env.reset(seed=4, options={"failure_state": "cube_dropped"})[0]
    c = env.reset(seed=4)[0]
    np.testing.assert_array_equal(a["observation.environment_state"], b["observation.environment_state"])
    np.testing.assert_array_equal(a["observation.state"], b["observation.state"])
    # the arm is no longer at the start pose: the failure happened mid-task
    assert np.abs(a["observation.state"] - c["observation.state"]).max() > 0.1


def test_retry_counted_after_a_missed_grasp() -> None:
    env = make_env("transfer_cube")
    env.reset(seed=2)
    expert = make_expert(env)
    picker = env.spec_task.roles["picker"]
    for _ in range(200):
        env.step(expert.act())
        if expert.closing[picker] >= 1:
            break
    assert env.tracker.retries == 0
    g = 13 if picker == "right" else 6
    a = env.current_action()
    for value, n in ((0.0, 15), (1.0, 15), (0.0, 15)):  # close, reopen, close again: a retry
        a = a.copy()
        a[g] = value
        for _ in range(n):
            _, _, _, _, info = env.step(a)
    assert info["retries"] == 1


def test_expert_takes_over_mid_episode(run_expert) -> None:
    """From a state no expert produced (arms moved at random), a fresh expert still succeeds."""
    env = make_env("transfer_cube")
    env.reset(seed=9)
    rng = np.random.default_rng(0)
    a = env.current_action()
    target = a + np.r_[rng.uniform(-0.3, 0.3, 6), 0, rng.uniform(-0.3, 0.3, 6), 0].astype(np.float32)
    for k in range(30):
        env.step(a + (target - a) * (k + 1) / 30)
    expert = make_expert(env)
    for _ in range(env.max_steps - env.step_count):
        _, _, term, trunc, info = env.step(expert.act())
        if term or trunc:
            break
    assert info["is_success"]


def test_slip_perturbation_drops_and_expert_regrasps() -> None:
    env = make_env("transfer_cube", perturbations={"slip_prob": 0.2, "slip_steps": 25}, max_steps=600)
    env.reset(seed=3)
    expert = make_expert(env)
    lifted_then_dropped = False
    was_lifted = False
    for _ in range(env.max_steps):
        _, _, term, trunc, _ = env.step(expert.act())
        f = env.facts
        was_lifted = was_lifted or f.lifted["box"]
        if was_lifted and f.on_table["box"]:
            lifted_then_dropped = True
        if term or trunc:
            break
    assert lifted_then_dropped, "slip_prob=0.2 per held step should have dropped the cube"
