"""The experimental towel scene (not a registered task): model, grasp pin, descriptor, geometry."""

import numpy as np
import pytest

from chi0.sim.experimental.towel import CORNERS, TowelFoldExpert, TowelScene, folded
from chi0.sim.tasks import TASKS


def test_towel_is_not_registered():
    assert not any(t.startswith("towel") for t in TASKS)


def test_flat_towel_descriptor_and_geometry():
    scene = TowelScene()
    scene.reset("default", np.random.default_rng(0))
    d = scene.descriptor()
    assert d.shape == (15,)
    corners = d[:12].reshape(4, 3)
    # flat: corners a towel side apart, centroid in the middle, all on the table
    assert np.linalg.norm(corners[0, :2] - corners[1, :2]) == pytest.approx(scene.cfg.size, abs=0.01)
    assert np.allclose(corners.mean(0)[:2], d[12:14], atol=0.01)
    g = scene.geometry()
    assert g.area_ratio == pytest.approx(1.0, abs=0.03)
    assert min(g.pair_dist) > 0.2 and not folded(g)
    assert set(scene.corner_ids) == set(CORNERS)


def test_ood_towel_is_crumpled():
    scene = TowelScene()
    scene.reset("ood", np.random.default_rng(1))
    assert scene.geometry().area_ratio < 0.95


def test_grasp_pin_engages_and_lifts_corner():
    """The expert's first phase: reach the near corners, close, and the pin holds them in the air."""
    scene = TowelScene()
    scene.reset("default", np.random.default_rng(0))
    expert = TowelFoldExpert(scene)
    for _ in range(260):
        scene.step(expert.act())
    for side, corner in (("left", "near_left"), ("right", "near_right")):
        assert scene.pinned(side) == scene.corner_ids[corner]
    z = scene.verts()[[scene.corner_ids["near_left"], scene.corner_ids["near_right"]], 2]
    assert (z > 0.04).all() and expert.stage >= 1
