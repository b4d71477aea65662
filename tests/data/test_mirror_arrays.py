"""Pure mirror transforms: sign maps, arm swap, image flip, camera pairing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chi0.data.augment import (
    ALOHA_SIGN_MAP,
    flip_images,
    load_sign_map,
    mirror_arms,
    mirror_frame,
    resolve_camera_map,
)


def test_aloha_sign_map_negates_yaw_and_roll_joints_only():
    signs = load_sign_map("aloha")
    assert signs.shape == (14,)
    x = np.arange(1, 15, dtype=np.float32)  # left = 1..7, right = 8..14
    y = mirror_arms(x, signs)
    # new left arm = old right arm with waist (0), forearm_roll (3), wrist_rotate (5) negated
    np.testing.assert_array_equal(y[:7], [-8, 9, 10, -11, 12, -13, 14])
    np.testing.assert_array_equal(y[7:], [-1, 2, 3, -4, 5, -6, 7])
    assert y.dtype == np.float32


def test_swap_only_preset_is_the_reference_mirror():
    x = np.arange(14, dtype=np.float32)
    np.testing.assert_array_equal(mirror_arms(x, load_sign_map("swap-only")), np.r_[x[7:], x[:7]])


@pytest.mark.parametrize("robot", ["aloha", "piper", "arx", "swap-only"])
def test_mirror_twice_is_identity(robot):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(20, 14)).astype(np.float32)
    signs = load_sign_map(robot)
    np.testing.assert_array_equal(mirror_arms(mirror_arms(x, signs), signs), x)


def test_sign_map_wrong_length_names_expected_sizes(tmp_path):
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"signs": [1, -1, 1]}))
    with pytest.raises(ValueError, match=r"3 entries, expected 7 .* or 14"):
        load_sign_map(path)


def test_sign_map_rejects_non_unit_and_asymmetric_maps(tmp_path):
    with pytest.raises(ValueError, match=r"\+1 or -1"):
        load_sign_map([1, 2, 1, 1, 1, 1, 1])
    with pytest.raises(ValueError, match="own inverse"):
        load_sign_map([1] * 7 + [-1] * 7)
    with pytest.raises(FileNotFoundError, match="robot preset"):
        load_sign_map(tmp_path / "missing.json")


def test_custom_json_map_with_bare_list(tmp_path):
    path = tmp_path / "robot.json"
    path.write_text(json.dumps([-1, -1, 1, 1, 1, 1, 1]))
    np.testing.assert_array_equal(load_sign_map(path)[:7], [-1, -1, 1, 1, 1, 1, 1])


def test_flip_images_reverses_width_only():
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    out = flip_images(img)
    np.testing.assert_array_equal(out[:, 0], img[:, 2])
    np.testing.assert_array_equal(flip_images(out), img)
    seq = np.stack([img, img + 1])
    np.testing.assert_array_equal(flip_images(seq)[1], flip_images(img + 1))


def test_camera_pairing_by_name_and_centred_camera():
    keys = ["observation.images.top_head", "observation.images.hand_left", "observation.images.hand_right"]
    cmap = resolve_camera_map(keys)
    assert cmap["observation.images.top_head"] == "observation.images.top_head"
    assert cmap["observation.images.hand_left"] == "observation.images.hand_right"
    assert cmap["observation.images.hand_right"] == "observation.images.hand_left"


def test_camera_map_errors_name_the_missing_camera():
    keys = ["observation.images.top", "observation.images.cam_left"]
    with pytest.raises(ValueError, match="cam_right"):
        resolve_camera_map(keys)
    with pytest.raises(KeyError, match="'wrist_a' is not in the dataset"):
        resolve_camera_map(keys, {"wrist_a": "top"})
    # an explicit map fixes it: the one-sided camera is declared centred
    assert resolve_camera_map(keys, {"cam_left": "cam_left"})["observation.images.cam_left"].endswith("cam_left")


def test_mirror_frame_moves_flipped_images_to_partner_camera():
    a = np.zeros((2, 4, 3), np.uint8)
    a[:, 0] = 255  # bright left column
    b = np.full((2, 4, 3), 7, np.uint8)
    frame = {"observation.images.left": a, "observation.images.right": b,
             "observation.state": np.arange(14, dtype=np.float32), "task": "t"}
    cmap = resolve_camera_map(["observation.images.left", "observation.images.right"])
    out = mirror_frame(frame, load_sign_map("aloha"), cmap)
    np.testing.assert_array_equal(out["observation.images.right"][:, -1], 255)  # flipped, moved
    np.testing.assert_array_equal(out["observation.images.left"], b)
    assert out["observation.state"][0] == -7.0
    assert out["task"] == "t"
    assert ALOHA_SIGN_MAP[0] == -1.0


def test_mirror_task_swaps_left_and_right_words():
    from chi0.data.augment import mirror_task

    src = "Pick up the cube with the right arm and hand it over to the left arm."
    assert mirror_task(src) == "Pick up the cube with the left arm and hand it over to the right arm."
    assert mirror_task(mirror_task(src)) == src
    assert mirror_task("Left first, then RIGHT") == "Right first, then LEFT"
