"""`chi0 data mirror|time-scale` end to end through the real argument parser."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.cli.main import build_parser
from chi0.data import open_dataset


def _run(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)  # called directly, so library errors reach the test


def test_cli_mirror_and_time_scale(image_dataset, tmp_path, capsys):
    assert _run(["data", "mirror", str(image_dataset), "--out", str(tmp_path / "m"), "--merge",
                 "--ratio", "1"]) == 0
    assert "augment.mirror:" in capsys.readouterr().out
    ds = open_dataset(tmp_path / "m")
    assert ds.num_episodes == 6
    assert _run(["data", "time-scale", str(image_dataset), "--out", str(tmp_path / "t"), "--factor", "3",
                 "--ratio", "1"]) == 0
    assert open_dataset(tmp_path / "t").episode_lengths == [3, 3, 4]


def test_cli_bad_inputs(image_dataset, tmp_path):
    with pytest.raises(ValueError, match="integer >= 2"):
        _run(["data", "time-scale", str(image_dataset), "--out", str(tmp_path / "t"), "--factor", "1"])
    with pytest.raises(ValueError, match="expected 7"):
        _run(["data", "mirror", str(image_dataset), "--out", str(tmp_path / "m"), "--signs", "1,-1"])
    with pytest.raises(KeyError, match="not in the dataset"):
        _run(["data", "mirror", str(image_dataset), "--out", str(tmp_path / "m"), "--camera-map",
              "front=top"])


def test_cli_sim_env_state_needs_the_recording_task(tmp_path):
    """`--env-state sim` on data no simulator task recorded: one error naming the file and the field."""
    pytest.importorskip("mujoco")
    from .augment_data import make_dataset

    src = make_dataset(tmp_path / "plain", cameras=("top",), env_dim=15, lengths=(3,))
    with pytest.raises(ValueError, match=r"plain: --env-state sim needs every episode to name one simulator task.*sim_task"):
        _run(["data", "mirror", str(src), "--out", str(tmp_path / "m"), "--env-state", "sim"])
    assert not (tmp_path / "m").exists()


def test_cli_custom_json_map_with_cameras(image_dataset, tmp_path):
    mp = tmp_path / "robot.json"
    mp.write_text('{"signs": [1, 1, 1, 1, 1, 1, -1], "cameras": {"left_wrist": "left_wrist", '
                  '"right_wrist": "right_wrist"}}')
    _run(["data", "mirror", str(image_dataset), "--out", str(tmp_path / "m"), "--robot", str(mp)])
    src, ds = open_dataset(image_dataset), open_dataset(tmp_path / "m")
    a, b = src.episode(0)["action"], ds.episode(0)["action"]
    np.testing.assert_array_equal(b[:, :6], a[:, 7:13])
    np.testing.assert_array_equal(b[:, 6], -a[:, 13])
    # wrist cameras declared self-mapped: only flipped, not swapped
    np.testing.assert_array_equal(ds.image("observation.images.left_wrist", 0),
                                  src.image("observation.images.left_wrist", 0)[:, ::-1])
