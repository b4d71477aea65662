"""The ALOHA preset shipped in the data layer equals the map the simulator derives from its model."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from chi0.data.augment import ALOHA_SIGN_MAP, load_sign_map


def _sim_map():
    try:
        mod = importlib.import_module("chi0.sim.mirror")
    except ModuleNotFoundError:
        pytest.skip("chi0.sim.mirror not built yet")
    fn = getattr(mod, "aloha_mirror_sign_map", None)
    if fn is None:
        pytest.skip("chi0.sim.mirror.aloha_mirror_sign_map not built yet")
    return np.asarray(fn(), dtype=np.float64).reshape(-1)


def test_aloha_preset_equals_simulator_derived_map():
    derived = _sim_map()
    assert derived.size in (7, 14)
    np.testing.assert_array_equal(load_sign_map(derived.tolist()), load_sign_map("aloha"))
    np.testing.assert_array_equal(np.asarray(ALOHA_SIGN_MAP), load_sign_map(derived.tolist())[:7])


def test_aloha_preset_matches_joint_axes_of_the_mjcf():
    """Independent of chi0.sim: yaw/roll joints (axis in the arm's sagittal plane) flip, pitch joints keep."""
    pytest.importorskip("gym_aloha")
    import xml.etree.ElementTree as ET
    from pathlib import Path

    import gym_aloha

    xml = Path(gym_aloha.__file__).parent / "assets" / "vx300s_left.xml"
    names = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
    axes = {j.get("name").split("/")[-1]: j.get("axis") for j in ET.parse(xml).iter("joint")}
    expected = []
    for n in names:
        axis = np.array([float(v) for v in axes[n].split()])
        expected.append(1.0 if abs(axis[1]) > 0.5 else -1.0)  # y axis = perpendicular to the sagittal plane
    np.testing.assert_array_equal(np.asarray(ALOHA_SIGN_MAP[:6]), expected)


def test_pose_mirror_is_the_reflected_rotation():
    from scipy.spatial.transform import Rotation

    from chi0.data.augment import mirror_poses

    rng = np.random.default_rng(0)
    quat = Rotation.random(3, random_state=1).as_quat(scalar_first=True)
    poses = np.concatenate([rng.normal(size=(3, 3)), quat], axis=1).reshape(1, 21).astype(np.float64)
    out = mirror_poses(poses)
    np.testing.assert_array_equal(mirror_poses(out), poses)
    m = np.diag([-1.0, 1.0, 1.0])
    for k in range(3):
        p = poses[0, 7 * k: 7 * k + 7]
        q = out[0, 7 * k: 7 * k + 7]
        np.testing.assert_allclose(q[:3], m @ p[:3])
        r = Rotation.from_quat(p[3:], scalar_first=True).as_matrix()
        np.testing.assert_allclose(Rotation.from_quat(q[3:], scalar_first=True).as_matrix(), m @ r @ m, atol=1e-12)
    with pytest.raises(ValueError, match="7 per object"):
        mirror_poses(np.zeros(6))
