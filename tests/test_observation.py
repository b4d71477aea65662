"""`chi0.observation`: openpi ↔ LeRobot both ways, and checks whose errors name the key and shape."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.keys import ENV_KEY, STATE_KEY, TASK_KEY, camera_key
from chi0.observation import (
    MissingKey,
    ObservationError,
    check_image,
    check_observation,
    from_openpi,
    lerobot_sources,
    to_openpi,
)

TOP = camera_key("top")


def _lerobot() -> dict:
    img = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    return {STATE_KEY: np.linspace(0, 1, 14).astype(np.float32), TOP: img, TASK_KEY: "pick"}


def test_openpi_and_back_is_the_same_observation():
    obs = _lerobot()
    msg = to_openpi(obs)
    assert set(msg) == {"state", "images", "prompt"} and msg["images"]["top"].shape == (3, 4, 6)  # CHW on the wire
    back = check_observation(from_openpi(msg), state_dim=14, cameras=("top",))
    assert set(back) == set(obs)
    np.testing.assert_array_equal(back[TOP], obs[TOP])  # transposed back to HWC
    np.testing.assert_array_equal(back[STATE_KEY], obs[STATE_KEY])
    assert back[TASK_KEY] == "pick"
    assert to_openpi(obs, indicator="positive")["prompt"] == "pick, Advantage: positive"


def test_sources_map_every_convention_to_lerobot_keys():
    msg = {"state": 1, "prompt": "p", "images": {"top": 2}, "observation/wrist/image": 3, ENV_KEY: 4, "delay": 0}
    assert lerobot_sources(msg) == {STATE_KEY: ("state",), TASK_KEY: ("prompt",), TOP: ("images", "top"),
                                    "observation.wrist.image": ("observation/wrist/image",), ENV_KEY: (ENV_KEY,),
                                    "delay": ("delay",)}
    with pytest.raises(ObservationError, match="expected a map"):
        lerobot_sources([1, 2])
    with pytest.raises(ObservationError, match="images: expected a map camera -> array"):
        lerobot_sources({"images": [1]})


@pytest.mark.parametrize(
    ("change", "expect"),
    [
        ({STATE_KEY: np.zeros(13, np.float32)}, r"observation\.state: expected shape \[14\], got \[13\]"),
        ({STATE_KEY: np.zeros((2, 7), np.float32)}, r"observation\.state: expected 1 dimensions, got shape \[2, 7\]"),
        ({STATE_KEY: "fourteen"}, r"observation\.state: expected a numpy array, got str"),
        ({TOP: np.zeros((4, 6, 3), np.float32)}, r"observation\.images\.top: dtype float32 not allowed"),
        ({TOP: np.zeros((4, 6, 5), np.uint8)}, r"observation\.images\.top: expected \[H, W, 3\] or \[3, H, W\]"),
        ({TASK_KEY: 5}, r"task: expected a string, got int"),
    ],
)
def test_bad_observations_name_the_key_and_what_was_expected(change, expect):
    with pytest.raises(ObservationError, match=expect):
        check_observation({**_lerobot(), **change}, state_dim=14, cameras=("top",))


def test_a_missing_key_is_a_key_error_naming_the_key():
    obs = _lerobot()
    del obs[TOP]
    with pytest.raises(MissingKey, match=r"^observation\.images\.top: missing \(the policy uses camera 'top'\)$"):
        check_observation(obs, state_dim=14, cameras=("top",))
    with pytest.raises(KeyError, match=r"observation\.environment_state: missing \(expected float32 \[3\]\)"):
        check_observation(_lerobot(), env_state_dim=3)


def test_vectors_come_back_as_float32_copies_and_image_sizes_are_checked():
    obs = {**_lerobot(), STATE_KEY: [0] * 14}
    out = check_observation(obs, state_dim=14)
    assert out[STATE_KEY].dtype == np.float32 and out[STATE_KEY].shape == (14,)
    assert check_image(np.zeros((3, 4, 6), np.uint8), TOP, (4, 6)) is True
    with pytest.raises(ObservationError, match=r"expected uint8 HWC shape \[8, 6, 3\], got \[4, 6, 3\]"):
        check_image(np.zeros((4, 6, 3), np.uint8), TOP, (8, 6))
