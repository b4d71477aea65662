"""LeRobot 0.4.4 opens what every `chi0 data` writer path writes, and reads the same values chi0 does.

Writers: `chi0 sim collect` (AV1 video cameras), `data mirror`, `data time-scale`, `data merge`,
`data select`, `data split`, and Stage Advantage's stage annotation (of a LeRobot-written dataset) and
labelling (`advantage_indicator` / `advantage` columns). LeRobot runs in
the side venv (`make lerobot-venv`); the test skips, with the reason, where that venv is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from .side_venv import run_side

pytestmark = pytest.mark.slow
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"  # shipped with the repo


@pytest.fixture(scope="module")
def written(tmp_path_factory, lerobot_python) -> dict[str, Path]:
    import json

    from chi0.advantage import AdvantageTrainConfig, annotate_dataset, label_dataset, train_estimator
    from chi0.cli.main import main
    from chi0.data import open_dataset

    root = tmp_path_factory.mktemp("writers")
    out = {k: root / k for k in ("collect", "mirror", "time_scale", "merge", "select", "label", "annotate")}
    assert main(["sim", "collect", "--task", "transfer_cube", "--episodes", "2", "--obs", "pixels", "--image-size",
                 "48x64", "--cameras", "top,left_wrist,right_wrist", "--max-steps", "40", "--workers", "1",
                 "--out", str(out["collect"])]) == 0
    assert main(["data", "mirror", str(out["collect"]), "--out", str(out["mirror"])]) == 0
    assert main(["data", "time-scale", str(out["collect"]), "--out", str(out["time_scale"]), "--factor", "2",
                 "--ratio", "1", "--merge"]) == 0
    assert main(["data", "merge", str(out["collect"]), str(out["mirror"]), "--out", str(out["merge"])]) == 0
    assert main(["data", "select", str(out["merge"]), "--episodes", "3,0", "--out", str(out["select"])]) == 0
    train_estimator(out["collect"], root / "est", AdvantageTrainConfig(variant="stage", steps=3, batch_size=8,
                                                                      hidden_dim=16, use_shared_trainer=False))
    label_dataset(out["collect"], root / "est", out["label"], interval=10, top=0.3)
    assert main(["data", "split", str(out["merge"]), "--subsets", "2", "--out", str(root / "split")]) == 0
    out["split"] = root / "split" / "subset_0"
    lerobot_written = FIXTURES / "v30_aloha_video"
    if lerobot_written.is_dir():
        n = open_dataset(lerobot_written).episode_lengths
        (root / "b.json").write_text(json.dumps({"num_stages": 2, "episodes": {str(e): [k // 2] for e, k in enumerate(n)}}))
        annotate_dataset(lerobot_written, root / "b.json", out["annotate"])
    else:
        del out["annotate"]
    return out


def test_lerobot_opens_every_chi0_writer_output_with_the_same_values(written):
    from chi0.data import open_dataset

    seen = run_side("readback.py", *map(str, written.values()))
    for name, root in written.items():
        got = seen[str(root)]
        ds = open_dataset(root)
        assert got["frames"] == ds.num_frames and got["episodes"] == ds.num_episodes, name
        assert got["fps"] == ds.fps and got["cameras"] == ds.camera_keys, name
        assert got["tasks"] == ds.tasks, name
        for g_text, row in got["items"].items():
            g = int(g_text)
            e, t = ds.locate(g)
            ep = ds.episode(e)
            for key, value in row.items():
                if key in ds.camera_keys:
                    frame = ds.image(key, g).astype(np.float64) / 255.0
                    assert value["shape"] == [3, *frame.shape[:2]], (name, key)
                    np.testing.assert_allclose(value["channel_mean"], frame.mean(axis=(0, 1)), atol=2 / 255,
                                               err_msg=f"{name} {key}")
                elif key == "task":
                    assert value == ds.task_of(g), name
                elif key in ep:
                    np.testing.assert_array_equal(np.asarray(value), np.asarray(ep[key][t], np.float64).reshape(-1),
                                                  err_msg=f"{name} {key} frame {g}")
        # LeRobot's delta_timestamps clamp at the episode end: the last frame's chunk repeats its action
        last = ds.episode(ds.num_episodes - 1)["action"][-1]
        assert got["last_chunk"]["action_is_pad"] == [False, True, True, True, True], name
        np.testing.assert_array_equal(np.asarray(got["last_chunk"]["action"]), np.tile(last, (5, 1)))
    labelled = seen[str(written["label"])]
    assert {"advantage", "advantage_indicator"} <= set(labelled["features"])
    assert any("advantage_indicator" in row for row in labelled["items"].values())
    if "annotate" in written:
        assert {"stage_index", "progress_gt"} <= set(seen[str(written["annotate"])]["features"])
