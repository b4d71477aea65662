"""Mirror kinematics: the derived sign map and mirrored replay."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from chi0.data.augment import mirror_arms, mirror_poses
from chi0.sim import aloha_mirror_sign_map, mirror_episode
from chi0.sim.collect import CollectConfig, run_episode
from chi0.sim.mirror import mirrored_task
from chi0.sim.model import arm_index, load_model
from chi0.sim.replay import initial_state_of, replay_actions


def _gripper_frames(model: mujoco.MjModel, data: mujoco.MjData, joints14: np.ndarray) -> np.ndarray:
    out = []
    for k, side in enumerate(("left", "right")):
        arm = arm_index(model, side)
        data.qpos[arm.qpos] = joints14[7 * k: 7 * k + 6]
    mujoco.mj_kinematics(model, data)
    for side in ("left", "right"):
        arm = arm_index(model, side)
        rot = data.xmat[arm.gripper_body].reshape(3, 3)
        pts = data.xpos[arm.gripper_body] + np.array([[0, 0, 0], [0.1, 0, 0.05], [0.13, 0, 0]]) @ rot.T
        out.append(pts)
    return np.stack(out)  # [2 arms, 3 points, xyz]


def test_sign_map_mirrors_forward_kinematics_of_random_poses() -> None:
    signs = aloha_mirror_sign_map()
    assert signs.shape == (14,) and set(np.unique(signs)) <= {-1.0, 1.0}
    model = load_model("transfer_cube")
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    reflect = np.array([-1.0, 1.0, 1.0])
    for _ in range(5):
        q = np.zeros(14)
        q[:6] = rng.uniform(-0.8, 0.8, 6)
        q[7:13] = rng.uniform(-0.8, 0.8, 6)
        frames = _gripper_frames(model, data, q)
        mirrored = _gripper_frames(model, data, mirror_arms(q.astype(np.float32), signs).astype(float))
        # the mirrored right arm is the reflection of the original left arm, and vice versa
        np.testing.assert_allclose(mirrored[1], frames[0] * reflect, atol=2e-4)
        np.testing.assert_allclose(mirrored[0], frames[1] * reflect, atol=2e-4)
        swapped = _gripper_frames(model, data, mirror_arms(q.astype(np.float32), np.ones(14)).astype(float))
        assert np.abs(swapped[1] - frames[0] * reflect).max() > 0.01  # swapping alone is not a mirror


def test_mirror_is_an_involution() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(5, 14)).astype(np.float32)
    signs = aloha_mirror_sign_map()
    np.testing.assert_array_equal(mirror_arms(mirror_arms(x, signs), signs), x)
    poses = rng.normal(size=(5, 14))
    np.testing.assert_array_equal(mirror_poses(mirror_poses(poses)), poses)
    with pytest.raises(ValueError, match="14"):
        mirror_arms(np.zeros((3, 12)), signs)


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_mirrored_episode_replays_in_mirrored_task(task: str) -> None:
    ep = run_episode(CollectConfig(task=task, seed=40), 0)
    assert ep["info"]["success"]
    original = {"action": ep["arrays"]["action"], "observation.state": ep["arrays"]["observation.state"],
                "observation.environment_state": ep["arrays"]["observation.environment_state"],
                "initial_state": initial_state_of(ep["info"])}
    mirrored = mirror_episode(original, task)
    res = replay_actions(mirrored_task(task), mirrored["initial_state"], mirrored["action"])
    assert res["success"], f"signed mirror of a {task} episode failed in {mirrored_task(task)}: {res}"
    swap_only = mirror_episode(original, task, signs=np.ones(14))
    res_swap = replay_actions(mirrored_task(task), swap_only["initial_state"], swap_only["action"])
    assert not res_swap["success"], "the swap-only mirror should not replay to success"
    # the mirrored observations are what the mirrored task's env reports at its start
    from chi0.sim import make_env

    env = make_env(mirrored_task(task))
    obs, _ = env.reset(options={"initial_state": mirrored["initial_state"]})
    np.testing.assert_allclose(obs["observation.state"], mirrored["observation.state"][0], atol=1e-5)
    np.testing.assert_allclose(obs["observation.environment_state"],
                               mirrored["observation.environment_state"][0], atol=1e-5)
