"""`chi0 data mirror` on simulator data writes the mirrored initial state and task, so the mirrored-replay check
of docs/augment.md runs: the signed mirror of a successful expert episode replays to success."""

from __future__ import annotations

import json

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
