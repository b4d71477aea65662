"""`chi0 data ...` end to end through the real entry point."""

from __future__ import annotations

import json

from chi0.cli.main import main
from chi0.data import open_dataset


def test_info_json(lerobot_fixtures, capsys):
    assert main(["data", "info", str(lerobot_fixtures / "v21_aloha_video"), "--json"]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert facts["version"] == "v2.1" and facts["episodes"] == 3 and facts["frames"] == 126
    assert facts["cameras"] == ["observation.images.top", "observation.images.left_wrist"]
    assert facts["tasks"] == ["transfer the cube", "insert the peg"]


def test_split_select_merge(lerobot_fixtures, tmp_path, capsys):
    src = lerobot_fixtures / "v30_aloha_video"
    assert main(["data", "split", str(src), "--subsets", "2", "--seed", "0", "--out", str(tmp_path / "s")]) == 0
    rec = json.loads((tmp_path / "s" / "split.json").read_text())
    assert sorted(e for g in rec["subsets"] for e in g) == [0, 1, 2]
    assert json.loads((tmp_path / "s.result.json").read_text())["job"] == "data split"
    assert main(["data", "select", str(src), "--episodes", "1-2", "--out", str(tmp_path / "sel")]) == 0
    assert open_dataset(tmp_path / "sel").episode_lengths == [55, 31]
    parts = [str(tmp_path / "s" / d) for d in rec["subset_dirs"]]
    assert main(["data", "merge", *parts, "--out", str(tmp_path / "m")]) == 0
    assert open_dataset(tmp_path / "m").num_frames == 126
    assert "data merge: " in capsys.readouterr().out


def test_errors_are_one_line(tmp_path, capsys):
    assert main(["data", "info", str(tmp_path / "missing")]) == 1
    err = capsys.readouterr().err
    assert "missing" in err and "Traceback" not in err
