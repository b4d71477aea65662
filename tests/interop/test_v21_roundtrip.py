"""v2.1 in, v2.1 out, checked by LeRobot itself: 0.3.3 (the last v2.1 release) opens what chi0 writes from
LeRobot 0.3.3's own v2.1 fixture with the same values, and 0.4.4's v2.1 -> v3.0 converter converts it with
equal values after conversion.

Writers covered on the v2.1 fixture: a plain copy, stage annotation, advantage labelling (prompt suffix in
tasks.jsonl plus the per-frame columns), mirror and time-scale (each merged with the originals). Both side
venvs are optional; each part skips, with the reason, where its venv is absent.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from .side_venv import SIDE, run_side, side_env

pytestmark = pytest.mark.slow


def _run_033(python: str, *args: str) -> Any:
    proc = subprocess.run([python, str(SIDE / "readback_v21.py"), *args], capture_output=True, text=True,
                          timeout=600, env=side_env(), cwd=SIDE.parents[2])
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-8000:])
        raise AssertionError(f"LeRobot 0.3.3 side venv: readback_v21.py failed (exit {proc.returncode}):\n"
                             f"{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def written(tmp_path_factory, lerobot_fixtures) -> dict[str, Path]:
    from chi0.advantage import AdvantageTrainConfig, annotate_dataset, label_dataset, train_estimator
    from chi0.data import open_dataset, select_episodes
    from chi0.data.augment import MirrorConfig, TimeScaleConfig, mirror_dataset, time_scale_dataset

    src = lerobot_fixtures / "v21_aloha_video"
    root = tmp_path_factory.mktemp("v21")
    out = {k: root / k for k in ("copy", "annotate", "label", "mirror", "time_scale")}
    select_episodes(src, [0, 1, 2], out["copy"])
    bounds = root / "bounds.json"
    bounds.write_text(json.dumps({"num_stages": 2, "episodes": {str(e): [n // 2] for e, n in
                                                                enumerate(open_dataset(src).episode_lengths)}}))
    annotate_dataset(src, bounds, out["annotate"])
    train_estimator(out["annotate"], root / "est", AdvantageTrainConfig(variant="stage", steps=3, batch_size=8,
                                                                       hidden_dim=16, use_shared_trainer=False))
    label_dataset(out["annotate"], root / "est", out["label"], interval=10, top=0.3)
    mirror_dataset(out["label"], out["mirror"], config=MirrorConfig(ratio=1.0, merge=True,
                                                                    camera_map={"top": "left_wrist"}))
    time_scale_dataset(out["label"], out["time_scale"], config=TimeScaleConfig(factor=2, ratio=0.5, merge=True))
    out["fresh"] = _fresh_v21(root / "fresh")
    return {"source": src, **out}


def _fresh_v21(root: Path) -> Path:
    """Written frame by frame: PNG images in parquet, several dtypes, an episode longer than LeRobot's
    100-frame image-stat sample."""
    from chi0.data import create_dataset

    rng = np.random.default_rng(0)
    w = create_dataset(root, 30, {"observation.state": {"dtype": "float32", "shape": [6], "names": None},
                                  "observation.effort": {"dtype": "float64", "shape": [2], "names": None},
                                  "flag": {"dtype": "int16", "shape": [1], "names": None},
                                  "observation.images.cam": {"dtype": "image", "shape": [32, 48, 3], "names": None}},
                       robot_type="piper", codebase_version="v2.1")
    for n, task in ((130, "fold the towel"), (20, "fold the towel, Advantage: positive")):
        for _ in range(n):
            w.add_frame({"observation.state": rng.normal(size=6).astype(np.float32),
                         "observation.effort": rng.normal(size=2), "flag": np.int16(rng.integers(-5, 5)),
                         "observation.images.cam": rng.integers(0, 256, (32, 48, 3), dtype=np.uint8), "task": task})
        w.save_episode({"success": n > 100})
    return w.finalize()


def test_lerobot_033_reads_what_chi0_writes_as_chi0_does(written, lerobot033_python):
    from chi0.data import open_dataset
    from chi0.data.v21 import sample_indices

    seen = _run_033(lerobot033_python, "--samples", "7,99,100,150,1000,20000", *map(str, written.values()))
    for n, want in seen["sample_indices"].items():
        assert sample_indices(int(n)).tolist() == want, n
    for name, root in written.items():
        got = seen["datasets"][str(root)]
        ds = open_dataset(root)
        assert ds.version == got["codebase_version"] == "v2.1", name
        assert (got["frames"], got["episodes"], got["fps"]) == (ds.num_frames, ds.num_episodes, ds.fps), name
        assert got["cameras"] == ds.camera_keys and got["tasks"] == {str(i): t for i, t in enumerate(ds.tasks)}, name
        cols = ds.columns()
        for key, values in got["columns"].items():
            np.testing.assert_array_equal(np.asarray(values), cols[key], err_msg=f"{name} {key}")
        assert set(got["columns"]) == {k for k, v in ds.features.items() if v["dtype"] not in ("video", "image")}
        for e, stats in got["episodes_stats"].items():
            mine = ds.episode_stats(int(e))
            assert set(stats) == set(mine), (name, e)
            for key, per in stats.items():
                for stat, value in per.items():
                    assert np.asarray(value).tolist() == mine[key][stat].tolist(), (name, e, key, stat)
        for g_text, item in got["items"].items():
            g = int(g_text)
            assert item["task"] == ds.task_of(g), name
            for key in ds.camera_keys:
                frame = ds.image(key, g).astype(np.float64) / 255.0
                np.testing.assert_allclose(item[key], frame.mean(axis=(0, 1)), atol=2 / 255, err_msg=f"{name} {key}")
    # the copy carries exactly the statistics LeRobot wrote for its own dataset
    assert seen["datasets"][str(written["copy"])]["episodes_stats"] == \
        seen["datasets"][str(written["source"])]["episodes_stats"]
    # labels where kai0's advantage-weighted training reads them: the prompt suffix and the per-frame column
    labelled = seen["datasets"][str(written["label"])]
    assert {t.rsplit(", Advantage: ", 1)[-1] for t in labelled["tasks"].values()} == {"positive", "negative"}
    assert "advantage_indicator" in labelled["columns"] and "advantage" in labelled["columns"]


def test_lerobot_044_converts_chi0_v21_to_v30_with_equal_values(written, lerobot_python, tmp_path):
    from chi0.data import open_dataset

    names = ("copy", "label", "mirror", "time_scale")
    seen = run_side("convert_v21.py", str(tmp_path), *(str(written[n]) for n in names))
    for name in names:
        src = open_dataset(written[name])
        rep = seen[str(written[name])]
        conv = open_dataset(rep["converted"])
        assert rep["version"] == conv.version == "v3.0" and rep["frames"] == src.num_frames, name
        assert conv.tasks == src.tasks and conv.episode_lengths == src.episode_lengths, name
        for e in range(src.num_episodes):
            for key, col in src.episode(e).items():
                np.testing.assert_array_equal(conv.episode(e)[key], col, err_msg=f"{name} {key} episode {e}")
            for key in src.video_keys:
                np.testing.assert_array_equal(conv.video_frames(key, e), src.video_frames(key, e),
                                              err_msg=f"{name} {key} episode {e}")
