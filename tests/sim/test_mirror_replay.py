"""`chi0 data mirror` on simulator data writes the mirrored initial state and task, so the mirrored-replay check
of docs/augment.md runs: the signed mirror of a successful expert episode replays to success."""

from __future__ import annotations

import json

import numpy as np

from chi0.cli.main import main
from chi0.data import open_dataset


def test_mirrored_sim_dataset_replays_to_success(tmp_path, capsys):
    src, mir = tmp_path / "src", tmp_path / "mir"
    assert main(["sim", "collect", "--task", "transfer_cube", "--episodes", "1", "--workers", "1",
                 "--out", str(src)]) == 0
    assert main(["data", "mirror", str(src), "--out", str(mir), "--env-state", "poses"]) == 0
    info = open_dataset(mir).episode_info(0)
    assert info["sim_task"] == "transfer_cube_mirrored" and len(info["sim_initial_qpos"]) > 16
    assert info["sim_initial_qpos"] != open_dataset(src).episode_info(0)["sim_initial_qpos"]
    assert main(["data", "replay", str(mir), "--json-out", str(tmp_path / "r.json")]) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["replayed"] == 1 and res["succeeded"] == 1


def test_towel_data_mirrors_its_cloth_descriptor_as_the_mirrored_scene_observes_it(tmp_path, capsys):
    """`--env-state sim` on towel data: the mirrored episode's first descriptor is the one the mirrored
    task observes from the mirrored initial state ('poses' cannot read a cloth descriptor: refused)."""
    from chi0.sim import make_env

    src, mir = tmp_path / "src", tmp_path / "mir"
    assert main(["sim", "collect", "--task", "towel_fold", "--episodes", "1", "--workers", "1", "--max-steps", "15",
                 "--keep-failures", "--out", str(src)]) == 0
    assert main(["data", "mirror", str(src), "--out", str(tmp_path / "poses"), "--env-state", "poses"]) == 1
    assert "15 values" in capsys.readouterr().err and not (tmp_path / "poses").exists()
    assert main(["data", "mirror", str(src), "--out", str(mir), "--env-state", "sim"]) == 0
    ep, info = open_dataset(mir).episode(0), open_dataset(mir).episode_info(0)
    env = make_env(info["sim_task"])
    obs, _ = env.reset(options={"initial_state": {"qpos": info["sim_initial_qpos"], "qvel": info["sim_initial_qvel"],
                                                  "ctrl": info["sim_initial_ctrl"]}})
    np.testing.assert_allclose(ep["observation.environment_state"][0], obs["observation.environment_state"],
                               atol=1e-5)
    original = open_dataset(src).episode(0)["observation.environment_state"][0]
    assert np.abs(ep["observation.environment_state"][0] - original).max() > 1e-3  # it did change


def test_replay_without_sim_metadata_names_the_cli_flag(tmp_path, capsys):
    from chi0.data import create_dataset

    w = create_dataset(tmp_path / "plain", fps=50, features={"action": {"dtype": "float32", "shape": [14],
                                                                        "names": None}})
    for _ in range(3):
        w.add_frame({"action": [0.0] * 14, "task": "t"})
    w.save_episode()
    w.finalize()
    assert main(["data", "replay", str(tmp_path / "plain")]) == 1
    err = capsys.readouterr().err
    assert "--task" in err and "pass task=" not in err
