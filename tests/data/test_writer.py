"""chi0 writes v3.0 datasets that reopen value for value and match LeRobot's schema."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from chi0.data import append_dataset, create_dataset, open_dataset
from chi0.data.format import DEFAULT_FEATURES

from .conftest import FEATURES, LENGTHS, TASKS, action, frame, state, top, wrist, write_synthetic

VIDEO_TOL = 8  # /255 on tiny, flat AV1/H.264 frames


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _check_content(ds, lengths, first_episode=0, tasks=TASKS):
    for ep, n in enumerate(lengths):
        e = first_episode + ep
        arrs = ds.episode(e)
        np.testing.assert_array_equal(arrs["observation.state"], np.stack([state(ep, t) for t in range(n)]))
        np.testing.assert_array_equal(arrs["action"], np.stack([action(ep, t) for t in range(n)]))
        np.testing.assert_array_equal(arrs["stage_index"], np.arange(n) // 4)
        np.testing.assert_array_equal(arrs["advantage_indicator"], np.arange(n) % 2 == 1)
        np.testing.assert_array_equal(arrs["episode_index"], np.full(n, e))
        vid = ds.video_frames("observation.images.top", e).astype(int)
        exp = np.stack([top(ep, t) for t in range(n)]).astype(int)
        assert np.abs(vid - exp).max() <= VIDEO_TOL
        g = int(ds.episode_from_index[e])
        for t in (0, n - 1):
            f = ds.frame(g + t)
            np.testing.assert_array_equal(f["observation.images.wrist"], wrist(ep, t))  # PNG: lossless
            assert f["task"] == tasks[ep] and int(f["index"]) == g + t
            assert f["advantage_indicator"] == bool(t % 2) and np.ndim(f["stage_index"]) == 0


def test_round_trip_several_files_and_chunks(synthetic):
    ds = open_dataset(synthetic)
    assert ds.version == "v3.0" and ds.fps == 10 and ds.robot_type == "test_bot"
    assert ds.episode_lengths == LENGTHS and ds.tasks == ["pick", "place", "wipe"]
    assert ds.camera_keys == ["observation.images.top", "observation.images.wrist"]
    _check_content(ds, LENGTHS)
    data_files = sorted((synthetic / "data").rglob("*.parquet"))
    video_files = sorted((synthetic / "videos").rglob("*.mp4"))
    assert len(data_files) >= 3 and len({p.parent for p in data_files}) >= 2  # several files, several chunks
    assert len(video_files) >= 3
    info = ds.episode_info(3)
    assert info["success"] is False and info["score"] == 30.0
    # episodes in a later video file restart at from_timestamp 0 or continue; either way frames are found above
    starts = [ds.episode_info(e)["videos/observation.images.top/from_timestamp"] for e in range(4)]
    assert starts[0] == 0.0


def test_stats_consistent_with_data(synthetic):
    ds = open_dataset(synthetic)
    cols = ds.columns()
    st = ds.stats["observation.state"]
    x = cols["observation.state"].astype(np.float64)
    np.testing.assert_allclose(st["mean"], x.mean(0), rtol=1e-9)
    np.testing.assert_allclose(st["std"], x.std(0), rtol=1e-9)
    np.testing.assert_array_equal(st["min"], x.min(0))
    assert int(st["count"][0]) == ds.num_frames
    img = ds.stats["observation.images.top"]
    assert np.asarray(img["mean"]).shape == (3, 1, 1)
    ep_stats = ds.episode_stats(1)["action"]
    np.testing.assert_allclose(ep_stats["max"], ds.episode(1)["action"].max(0))


def _fixture_content_writer(root, fixture_root, codec="av1"):
    info = json.loads((fixture_root / "meta" / "info.json").read_text())
    feats = {k: v for k, v in info["features"].items() if k not in DEFAULT_FEATURES}
    w = create_dataset(root, fps=50, features=feats, robot_type="aloha", video_codec=codec)
    tasks = ["transfer the cube", "insert the peg", "transfer the cube"]
    for ep, n in enumerate([40, 55, 31]):
        for t in range(n):
            j = np.arange(14)
            w.add_frame({
                "observation.state": (ep * 100 + t + j / 100).astype(np.float32),
                "action": (-(ep * 100 + t) - j / 100).astype(np.float32),
                "observation.images.top": np.full((48, 64, 3), [(5 * t) % 256, (40 * ep) % 256, 128], np.uint8),
                "observation.images.left_wrist": np.full((48, 64, 3), [128, (5 * t) % 256, (40 * ep) % 256],
                                                         np.uint8),
                "task": tasks[ep],
            })
        w.save_episode()
    return w.finalize(), info


def test_schema_matches_lerobot_v30_fixture(lerobot_fixtures, tmp_path):
    fx = lerobot_fixtures / "v30_aloha_video"
    root, fx_info = _fixture_content_writer(tmp_path / "same", fx)
    assert json.loads((root / "meta" / "info.json").read_text()) == fx_info
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet"):
        a, b = pq.read_schema(fx / rel), pq.read_schema(root / rel)
        assert a.names == b.names, rel
        assert [str(f.type) for f in a] == [str(f.type) for f in b], rel
    hf = lambda p: json.loads(pq.read_schema(p).metadata[b"huggingface"])["info"]["features"]  # noqa: E731
    assert hf(fx / "data/chunk-000/file-000.parquet") == hf(root / "data/chunk-000/file-000.parquet")
    assert json.loads(pq.read_schema(root / "meta/tasks.parquet").metadata[b"pandas"])["index_columns"] == \
        ["__index_level_0__"]
    # the episode rows locate data and video exactly as LeRobot does
    loc = [c for c in pq.read_schema(fx / "meta/episodes/chunk-000/file-000.parquet").names if not c.startswith("stats/")]
    assert pq.read_table(fx / "meta/episodes/chunk-000/file-000.parquet", columns=loc).to_pylist() == \
        pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet", columns=loc).to_pylist()
    assert pq.read_table(fx / "meta/tasks.parquet").to_pylist() == pq.read_table(root / "meta/tasks.parquet").to_pylist()
    # stats.json: same features and stat names; exact stats (min/max/mean/count) agree with LeRobot's
    sa = json.loads((fx / "meta/stats.json").read_text())
    sb = json.loads((root / "meta/stats.json").read_text())
    assert set(sa) == set(sb) and all(set(sa[k]) == set(sb[k]) for k in sa)
    for k in ("observation.state", "action", "index", "timestamp"):
        for s in ("min", "max", "mean", "std", "count"):
            np.testing.assert_allclose(sb[k][s], sa[k][s], rtol=1e-6, err_msg=f"{k}/{s}")
    # and the parquet data itself is identical
    assert pq.read_table(fx / "data/chunk-000/file-000.parquet").equals(pq.read_table(root / "data/chunk-000/file-000.parquet"))


def test_h264_option(tmp_path):
    feats = {k: v for k, v in FEATURES.items() if k != "observation.images.wrist"}
    root = write_synthetic(tmp_path / "h264", lengths=[6, 5], codec="h264", small_files=False, features=feats)
    ds = open_dataset(root)
    assert ds.features["observation.images.top"]["info"]["video.codec"] == "h264"
    vid = ds.video_frames("observation.images.top", 1).astype(int)
    assert np.abs(vid - np.stack([top(1, t) for t in range(5)]).astype(int)).max() <= VIDEO_TOL


def test_append_keeps_existing_files(synthetic, tmp_path):
    import shutil

    root = tmp_path / "app"
    shutil.copytree(synthetic, root)
    before = _tree_digest(root)
    w = append_dataset(root)
    for t in range(5):
        w.add_frame(frame(0, t) | {"task": "new task"})
    w.save_episode({"success": True})
    w.finalize()
    after = _tree_digest(root)
    changed = {k for k in before if before[k] != after.get(k)}
    assert changed <= {"meta/info.json", "meta/stats.json", "meta/tasks.parquet"}, changed
    ds = open_dataset(root)
    assert ds.num_episodes == len(LENGTHS) + 1 and ds.episode_lengths[-1] == 5
    assert ds.tasks[-1] == "new task" and ds.frame(ds.num_frames - 1)["task"] == "new task"
    _check_content(ds, LENGTHS)
    _check_content(ds, [5], first_episode=len(LENGTHS), tasks=["new task"])
    assert int(ds.stats["observation.state"]["count"][0]) == ds.num_frames


def test_failed_write_leaves_nothing(tmp_path):
    root = tmp_path / "broken"
    w = create_dataset(root, fps=10, features=FEATURES)
    w.add_frame(frame(0, 0))
    with pytest.raises(ValueError, match="observation.state"):
        w.add_frame(frame(0, 1) | {"observation.state": np.zeros(5, np.float32)})
    with pytest.raises(KeyError, match="task|lacks"):
        w.add_frame({k: v for k, v in frame(0, 1).items() if k != "action"})
    w.abort()
    assert not root.exists() and not any(tmp_path.iterdir())
    with pytest.raises(RuntimeError), create_dataset(root, fps=10, features=FEATURES) as w2:
        w2.add_frame(frame(0, 0))
        raise RuntimeError("crash mid-recording")
    assert not root.exists() and not any(tmp_path.iterdir())
    (root).mkdir()
    with pytest.raises(FileExistsError):
        create_dataset(root, fps=10, features=FEATURES)


def test_bad_frames_rejected(tmp_path):
    w = create_dataset(tmp_path / "x", fps=10, features=FEATURES)
    with pytest.raises(ValueError, match="task"):
        w.add_frame({k: v for k, v in frame(0, 0).items() if k != "task"})
    with pytest.raises(ValueError, match="uint8"):
        w.add_frame(frame(0, 0) | {"observation.images.top": np.zeros((4, 4, 3), np.uint8)})
    with pytest.raises(KeyError, match="undeclared"):
        w.add_frame(frame(0, 0) | {"bogus": 1})
    with pytest.raises(ValueError, match="no frames"):
        w.save_episode()
    w.abort()
