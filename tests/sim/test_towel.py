"""towel_fold: the flexcomp towel scene, grasp pin, descriptor and its mirror, the fold expert, stages,
milestones, failure-state recovery, mirrored replay, collection and pixels."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from chi0.sim import FAILURE_STATES, MILESTONES, NUM_STAGES, TASKS, make_env, make_expert
from chi0.sim.collect import CollectConfig, collect, run_episode
from chi0.sim.mirror import mirror_episode
from chi0.sim.replay import replay_actions, replay_dataset
from chi0.sim.stages import StageSegment, check_segments
from chi0.sim.tasks.towel.cloth import CORNERS, PAIR_TOL, TowelConfig, build_model, folded, mirror_descriptor
from chi0.sim.tasks.towel.env import towel_conditions

TASK = "towel_fold"


def test_registered_with_four_stages_and_milestones_summing_to_100() -> None:
    for task in (TASK, "towel_fold_mirrored"):
        assert task in TASKS and NUM_STAGES[task] == 4
        assert list(MILESTONES[task]) == ["grasp", "lift", "fold", "release"]
        assert sum(MILESTONES[task].values()) == 100
        assert len(FAILURE_STATES[task]) == 4


def test_even_grid_is_rejected() -> None:
    with pytest.raises(ValueError, match="odd"):
        build_model(TowelConfig(grid=8))


def test_flat_towel_observation_descriptor_and_info() -> None:
    env = make_env(TASK)
    obs, info = env.reset(seed=0)
    d = obs["observation.environment_state"]
    assert d.shape == (15,) and env.observation_space.contains(obs)
    corners = d[:12].reshape(4, 3)
    size = env.towel_config.size
    assert np.linalg.norm(corners[0, :2] - corners[1, :2]) == pytest.approx(size, abs=0.005)
    assert np.allclose(corners.mean(0)[:2], d[12:14], atol=0.005)
    assert 0.0 <= corners[:, 0].mean() <= 0.03 + 1e-6  # default: right of centre, by up to 3 cm
    g = env.towel.geometry(env.data)
    assert g.area_ratio == pytest.approx(1.0, abs=0.03) and not folded(g)
    assert "grasp_pin" in info and "equality" in info["grasp_pin"]
    assert set(env.towel.corner_ids) == set(CORNERS)
    # the towel at rest stays at rest under held commands (no creeping, no divergence)
    hold = env.current_action()
    for _ in range(50):
        obs, *_ = env.step(hold)
    after = obs["observation.environment_state"].reshape(5, 3)
    np.testing.assert_allclose(after[:, :2], d.reshape(5, 3)[:, :2], atol=2e-3)
    assert np.all(np.abs(after[:, 2]) < 0.005)  # settled onto the table, not through it


def test_mirrored_initial_state_gives_the_mirrored_descriptor() -> None:
    env = make_env(TASK, init="wide")
    obs, _ = env.reset(seed=4)
    mirrored = mirror_episode({"initial_state": env.get_state()}, TASK)["initial_state"]
    menv = make_env("towel_fold_mirrored")
    mobs, _ = menv.reset(options={"initial_state": mirrored})
    np.testing.assert_allclose(mobs["observation.environment_state"],
                               mirror_descriptor(obs["observation.environment_state"]), atol=1e-5)
    # the mirrored task samples the mirror image of the original distribution (towel left of centre)
    assert make_env("towel_fold_mirrored").reset(seed=0)[0]["observation.environment_state"][12] <= 1e-6


def test_ood_towel_lands_crumpled() -> None:
    env = make_env(TASK, init="ood")
    env.reset(seed=1)
    g = env.towel.geometry(env.data)
    assert g.area_ratio < 0.95 and np.isfinite(env.towel.verts(env.data)).all()


def test_expert_folds_in_a_long_staged_episode_and_the_mirror_replays() -> None:
    ep = run_episode(CollectConfig(task=TASK, seed=2, extra_steps_after_success=0), 0)
    info = ep["info"]
    assert info["success"] and info["score"] == 100
    assert info["seconds"] >= 15.0  # slow, deliberate stages
    segs = [StageSegment(**d) for d in info["stage_segments"]]
    check_segments(segs, len(ep["stage_index"]))
    assert [s.stage for s in segs] == [0, 1, 2, 3]  # every stage, in order, never back
    mirrored = mirror_episode({"action": ep["arrays"]["action"],
                               "initial_state": {k: np.asarray(info[f"sim_initial_{k}"]) for k in
                                                 ("qpos", "qvel", "ctrl")}}, TASK)
    assert replay_actions("towel_fold_mirrored", mirrored["initial_state"], mirrored["action"])["success"]


@pytest.mark.parametrize("failure", [
    "one_corner_held",
    # the suite's slowest recovery test (132 s beside other work, 10x the others); its 10-seed row is in docs/sim.md
    pytest.param("towel_twisted", marks=pytest.mark.evidence),
    pytest.param("corner_slipped", marks=pytest.mark.slow), pytest.param("fold_misaligned", marks=pytest.mark.slow)])
def test_expert_recovers_from_failure_state(failure: str) -> None:
    env = make_env(TASK)
    env.reset(seed=1, options={"failure_state": failure})
    start = env.towel.geometry(env.data)
    if failure == "fold_misaligned":  # it starts folded, but off by more than the rule allows
        assert max(start.pair_dist) > PAIR_TOL and all(p is None for p in env.facts.pins.values())
    if failure in ("one_corner_held", "corner_slipped"):  # exactly one corner still pinned
        assert sum(p is not None for p in env.facts.pins.values()) == 1
    expert = make_expert(env)
    info: dict = {}
    for _ in range(env.max_steps):
        _, _, term, trunc, info = env.step(expert.act())
        if term or trunc:
            break
    assert info["is_success"] and max(info["fold_pair_dist"]) < PAIR_TOL


def test_misaligned_fold_holds_still_until_someone_fixes_it() -> None:
    """A failure state must stay failed by itself: a sheared fold relaxed back within the rule."""
    env = make_env(TASK)
    for seed in range(2, 8):
        env.reset(seed=seed, options={"failure_state": "fold_misaligned"})
        start = max(env.towel.geometry(env.data).pair_dist)
        hold = env.current_action()
        for _ in range(50):  # 1 s with the arms still
            _, _, _, _, info = env.step(hold)
        end = max(info["fold_pair_dist"])
        assert 0.04 <= start <= 0.07 and not info["is_success"]
        assert end > max(PAIR_TOL, start - 0.01), (seed, start, end)  # no better by itself


def test_an_edge_held_with_the_arms_crossed_counts_as_held() -> None:
    """A towel turned by 180° (ood) puts far_right in the left hand: still two adjacent corners."""
    env = make_env(TASK)
    env.reset(seed=0)
    t = env.towel
    t.place(env.data, np.zeros(2), float(np.pi))
    mujoco.mj_forward(env.model, env.data)
    t.restore_pins(env.data, {"left": t.corner_ids["far_right"], "right": t.corner_ids["far_left"]})
    facts = env.reader.read(env.data)
    assert facts.held_edge == ("far_right", "far_left")
    assert facts.partner_dist() == pytest.approx(env.towel_config.size, abs=0.01)  # flat: a full edge apart
    assert towel_conditions(facts)["grasp"]


def test_failure_states_reset_reproducibly() -> None:
    for name in ("towel_twisted", "one_corner_held"):
        a = make_env(TASK).reset(seed=2, options={"failure_state": name})[0]
        b = make_env(TASK).reset(seed=2, options={"failure_state": name})[0]
        np.testing.assert_array_equal(a["observation.environment_state"], b["observation.environment_state"])


def test_rigid_perturbations_are_refused_when_the_env_is_built() -> None:
    with pytest.raises(ValueError, match="slip_prob.*supports action_noise"):
        make_env(TASK, perturbations={"slip_prob": 0.1})
    make_env(TASK, perturbations={"action_noise": 0.01})  # the one that acts on the cloth


def test_pixels_show_the_towel_from_top_and_wrist_cameras() -> None:
    env = make_env(TASK, obs="pixels", cameras=("top", "left_wrist"), image_size=(96, 128))
    obs, _ = env.reset(seed=0)
    assert "observation.environment_state" not in obs  # honest pixels: no descriptor
    expert = make_expert(env)
    for _ in range(120):  # the left arm over its corner: the towel fills part of the wrist view
        obs, *_ = env.step(expert.act())
    shown = {cam: env.render_camera(cam).astype(np.int32) for cam in ("top", "left_wrist")}
    env.towel.place(env.data, np.array([0.0, 2.0]))  # the towel taken away, nothing else changed
    mujoco.mj_forward(env.model, env.data)
    for cam, img in shown.items():
        changed = np.abs(img - env.render_camera(cam).astype(np.int32)).max(-1) > 30
        assert changed.mean() > 0.01, cam


@pytest.mark.slow
def test_collect_and_replay_a_towel_dataset(tmp_path) -> None:
    summary = collect(tmp_path / "towel", CollectConfig(task=TASK, episodes=1, seed=5))
    assert summary["success_rate"] == 1.0
    res = replay_dataset(summary["dataset"])
    assert res["succeeded"] == 1
