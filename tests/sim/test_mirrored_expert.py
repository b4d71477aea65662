"""A `_mirrored` task's scripted expert is the geometric mirror of the original task's (issue 25 §5).

Mirror augmentation (chi0.data.augment, through chi0.sim.mirror) turns an original demonstration into
one of the mirrored task. If the mirrored task's own expert solves the task differently (until issue
25 §5 its receiving wrist turned to +1.6 rad where the mirrored demonstrations turn it to −1.6 rad), a
policy pretrained on one and trained on the other learns two hand poses for one prompt. These tests
collect an original expert episode, mirror it with the data-layer mirror, run the mirrored task's
expert from the mirrored initial state and compare the joint trajectories.

What "agree" can mean is set by the physics: the two arms of gym-aloha's model do not respond exactly
alike (replaying the mirrored actions open-loop in the mirrored task already differs from the mirrored
states by 0.005 rad on average, 0.05 on the receiver's gripper reading), so the bounds below sit well
above that floor and far below the old expert's (0.19–0.21 mean, 1.9–2.6 rad on the wrist).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from chi0.keys import STATE_KEY
from chi0.sim import aloha_mirror_sign_map, make_env, make_expert
from chi0.sim.collect import CollectConfig, run_episode
from chi0.sim.expert import MIRROR_X, mirror_rot, rot_x, rot_y, rot_z
from chi0.sim.ik import ArmIK
from chi0.sim.mirror import mirror_episode, mirror_physics_state, mirrored_task
from chi0.sim.model import arm_index, load_model
from chi0.sim.replay import initial_state_of

WRIST_ROTATE = (5, 12)  # left, right wrist rotate in the 14-d joint layout
MEAN_BOUND = 0.05  # rad, mean |Δ| over all joints and steps
JOINT_BOUND = 0.15  # rad (or normalised gripper opening), mean |Δ| of any one joint


def test_mirror_rot_is_the_sign_map_in_rotation_space() -> None:
    """One source of truth: the rotation the expert mirrors its targets with is what the joint sign map
    measured on the MuJoCo model (chi0.sim.mirror) does to the other arm's gripper."""
    model = load_model("transfer_cube")
    signs = aloha_mirror_sign_map().astype(np.float64)[:6]
    ik = {side: ArmIK(model, arm_index(model, side)) for side in ("left", "right")}
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-0.8, 0.8, size=6)
        for a, b in (("right", "left"), ("left", "right")):
            pos_a, rot_a = ik[a].fk(q)
            pos_b, rot_b = ik[b].fk(signs * q)
            np.testing.assert_allclose(rot_b, mirror_rot(rot_a), atol=1e-4)  # the XML is symmetric to ~1e-5
            np.testing.assert_allclose(pos_b, MIRROR_X @ pos_a, atol=1e-4)
    r = rot_z(0.3) @ rot_x(np.pi / 2) @ rot_y(0.7)
    np.testing.assert_allclose(mirror_rot(mirror_rot(r)), r, atol=1e-12)  # an involution
    assert np.linalg.det(mirror_rot(r)) == pytest.approx(1.0)  # a rotation, not a reflection
    # the old mirrored targets (a half-turn about the vertical) are NOT the mirror of the hand-over pose
    assert np.abs(rot_z(np.pi) @ rot_x(np.pi / 2) - mirror_rot(rot_x(np.pi / 2))).max() > 1.0


def test_mirrored_physics_state_reflects_the_fingers() -> None:
    """An arm mid-grasp with its fingers off-centre: the mirrored physics state puts every finger body of
    the other arm at the reflection of this one's (the left finger's image is the right finger)."""
    model = load_model("transfer_cube")
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    qpos = data.qpos.copy()
    for side in ("left", "right"):
        arm = arm_index(model, side)
        qpos[arm.qpos] = rng.uniform(-0.5, 0.5, size=6)
        qpos[list(arm.finger_qpos)] = [rng.uniform(0.02, 0.04), -rng.uniform(0.005, 0.02)]  # not symmetric
    state = {"qpos": qpos, "qvel": np.zeros(model.nv), "ctrl": np.zeros(model.nu)}
    mirrored = mirror_physics_state(state, "transfer_cube")

    def fingers(q: np.ndarray) -> np.ndarray:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        return np.array([[data.xpos[model.body(f"vx300s_{arm}/{f}_finger_link").id] for f in ("left", "right")]
                         for arm in ("left", "right")])  # [arm, finger, xyz]

    before, after = fingers(qpos), fingers(mirrored["qpos"])
    # arm a's left/right finger ↔ the other arm's right/left finger, reflected through x = 0
    np.testing.assert_allclose(after, (before @ MIRROR_X)[::-1, ::-1], atol=1e-4)


def test_original_tasks_targets_are_untouched() -> None:
    """The original tasks' experts use their orientation targets as written (same object, same bits)."""
    r = rot_z(0.0) @ rot_x(np.pi / 2)
    for task in ("transfer_cube", "handover_bin", "insertion", "towel_fold"):
        env = make_env(task)
        env.reset(seed=0)
        assert make_expert(env).task_rot(r) is r
        env_m = make_env(mirrored_task(task))
        env_m.reset(seed=0)
        np.testing.assert_allclose(make_expert(env_m).task_rot(r), mirror_rot(r))


def _compare(task: str, seed: int, steps: int | None) -> dict[str, object]:
    """Original expert episode (collected as `chi0 sim collect` does, state mode) → data-layer mirror →
    the mirrored task's expert from the mirrored initial state, for as many steps."""
    ep = run_episode(CollectConfig(task=task, seed=seed, max_steps=steps, extra_steps_after_success=0), 0)
    mirrored = mirror_episode({STATE_KEY: ep["arrays"][STATE_KEY], "initial_state": initial_state_of(ep["info"])},
                              task)
    want = mirrored[STATE_KEY]
    env = make_env(mirrored_task(task), max_steps=steps or len(want) + 100)
    obs, _ = env.reset(options={"initial_state": mirrored["initial_state"]})
    np.testing.assert_allclose(obs[STATE_KEY], want[0], atol=1e-5)
    expert = make_expert(env)
    got = [obs[STATE_KEY]]
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
        got.append(obs[STATE_KEY])
    n = min(len(want), len(got))
    return {"want": want[:n], "got": np.array(got[:n]), "original_success": ep["info"]["success"],
            "mirrored_success": bool(info["is_success"])}


def _peak(x: np.ndarray, j: int) -> float:
    return float(x[np.argmax(np.abs(x[:, j])), j])


CASES = [
    pytest.param("transfer_cube", 0, None, id="transfer_cube-0"),
    pytest.param("transfer_cube", 1, None, id="transfer_cube-1"),
    pytest.param("insertion", 0, None, id="insertion-0"),
    # the first cube's hand-over, the receiver's roll over the bin and its release (the whole episode
    # is 1036 steps; the later cubes repeat the same motions)
    pytest.param("handover_bin", 0, 450, id="handover_bin-0-first-cube"),
    pytest.param("towel_fold", 0, 400, id="towel_fold-0-grasp-and-lift",
                 marks=pytest.mark.evidence),  # cloth: 22-55 s; its figure is in docs/sim.md (make test stays < 15 min)
]


@pytest.mark.parametrize(("task", "seed", "steps"), CASES)
def test_mirrored_expert_is_the_mirror_of_the_original(task: str, seed: int, steps: int | None) -> None:
    res = _compare(task, seed, steps)
    want, got = res["want"], res["got"]
    assert len(want) > 100
    if steps is None:  # whole episodes: both experts succeed
        assert res["original_success"] and res["mirrored_success"], res
    diff = np.abs(want - got)
    per_joint = diff.mean(axis=0)
    assert diff.mean() < MEAN_BOUND, f"{task} seed {seed}: mean |Δ| {diff.mean():.3f} rad; per joint {per_joint.round(3)}"
    assert per_joint.max() < JOINT_BOUND, (f"{task} seed {seed}: joint {int(per_joint.argmax())} differs by "
                                           f"{per_joint.max():.3f} on average; per joint {per_joint.round(3)}")
    for j in WRIST_ROTATE:  # where a wrist turns far, it turns the same way in both
        if abs(_peak(want, j)) > 0.3:
            assert np.sign(_peak(got, j)) == np.sign(_peak(want, j)), (
                f"{task} seed {seed}: wrist rotate {j} peaks at {_peak(got, j):+.2f} rad in the mirrored "
                f"task's expert but {_peak(want, j):+.2f} in the mirror of the original")
