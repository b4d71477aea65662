"""LeRobot v2.1 in, v2.1 out: chi0 writes the layout, files and statistics LeRobot 0.3.3 writes.

The reference is `v21_aloha_video`, written by the real LeRobot 0.3.3 (its README gives the content
formulas): copying it through chi0 gives back the same bytes for every meta file and mp4 and equal
parquet tables; writing its content from scratch through `add_frame` gives back the same meta files
(statistics included) and data; every dataset-transforming job keeps v2.1 unless `format` says otherwise.
"""

from __future__ import annotations

import filecmp
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from chi0.data import (
    append_dataset,
    create_dataset,
    merge_datasets,
    open_dataset,
    select_episodes,
    with_columns,
)
from chi0.data.augment import (
    MirrorConfig,
    TimeScaleConfig,
    load_sign_map,
    mirror_arms,
    mirror_dataset,
    time_scale_dataset,
)
from chi0.data.format import DEFAULT_FEATURES

V21_META = ("meta/info.json", "meta/episodes.jsonl", "meta/tasks.jsonl", "meta/episodes_stats.jsonl")
LENGTHS = [40, 55, 31]
TASKS = ["transfer the cube", "insert the peg", "transfer the cube"]


@pytest.fixture(scope="module")
def v21(lerobot_fixtures) -> Path:
    return lerobot_fixtures / "v21_aloha_video"


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _lerobot_files(root: Path) -> list[str]:
    return [f for f in _files(root) if f.split("/")[0] in ("meta", "data", "videos")]


def _assert_same_parquet(a: Path, b: Path) -> None:
    ta, tb = pq.read_table(a), pq.read_table(b)
    assert ta.schema.equals(tb.schema, check_metadata=True), (a, ta.schema, tb.schema)
    assert ta.equals(tb), a


def _frame(ep: int, t: int) -> dict[str, np.ndarray]:
    """The fixture's content formulas (its README)."""
    j = np.arange(14)
    return {
        "observation.state": (ep * 100 + t + j / 100).astype(np.float32),
        "action": (-(ep * 100 + t) - j / 100).astype(np.float32),
        "observation.images.top": np.broadcast_to(np.array([(5 * t) % 256, (40 * ep) % 256, 128], np.uint8),
                                                  (48, 64, 3)).copy(),
        "observation.images.left_wrist": np.broadcast_to(np.array([128, (5 * t) % 256, (40 * ep) % 256], np.uint8),
                                                         (48, 64, 3)).copy(),
    }


def test_copy_of_a_lerobot_v21_dataset_is_the_same_files(v21, tmp_path):
    out = select_episodes(v21, [0, 1, 2], tmp_path / "copy")  # the default keeps the input's version
    assert open_dataset(out).version == "v2.1"
    assert _files(out) == _lerobot_files(v21)  # same layout, no stats.json, no chi0 extras
    for rel in V21_META:
        assert (out / rel).read_text() == (v21 / rel).read_text(), rel
    for p in (v21 / "videos").rglob("*.mp4"):
        assert filecmp.cmp(p, out / p.relative_to(v21), shallow=False), p
    for p in (v21 / "data").rglob("*.parquet"):
        _assert_same_parquet(p, out / p.relative_to(v21))


def test_writing_the_content_frame_by_frame_gives_lerobot_s_files(v21, tmp_path):
    src = open_dataset(v21)
    feats = {k: v for k, v in src.features.items() if k not in DEFAULT_FEATURES}
    w = create_dataset(tmp_path / "fresh", 50, feats, robot_type="aloha", codebase_version="v2.1")
    for ep, n in enumerate(LENGTHS):
        for t in range(n):
            w.add_frame({**_frame(ep, t), "task": TASKS[ep]})
        w.save_episode()
    out = w.finalize()
    # statistics (cameras from LeRobot 0.3.3's frame sample, numbers in their own dtype), info, tasks, episodes
    for rel in V21_META:
        assert (out / rel).read_text() == (v21 / rel).read_text(), rel
    for p in (v21 / "data").rglob("*.parquet"):
        _assert_same_parquet(p, out / p.relative_to(v21))
    ds = open_dataset(out)
    for e in range(3):  # our own AV1 encode of the same frames: within the codec's loss
        for key in ds.video_keys:
            got = ds.video_frames(key, e).astype(int)
            want = np.stack([_frame(e, t)[key] for t in range(LENGTHS[e])]).astype(int)
            assert np.abs(got - want).max() <= 6, (key, e)


def test_reordered_selection_renumbers_and_recomputes_what_changes(v21, tmp_path):
    src = open_dataset(v21)
    out = open_dataset(select_episodes(src, [2, 0], tmp_path / "sel"))
    assert out.version == "v2.1" and out.episode_lengths == [31, 40] and out.tasks == ["transfer the cube"]
    for i, e in enumerate([2, 0]):
        for key in ("observation.state", "action", "timestamp", "frame_index"):
            np.testing.assert_array_equal(out.episode(i)[key], src.episode(e)[key])
        assert filecmp.cmp(src.video_location("observation.images.top", e)[0],
                           out.video_location("observation.images.top", i)[0], shallow=False)
        assert out.episode_stats(i)["observation.state"]["mean"].tolist() == \
            src.episode_stats(e)["observation.state"]["mean"].tolist()
    np.testing.assert_array_equal(out.episode(1)["index"], np.arange(31, 71))
    np.testing.assert_array_equal(out.episode(1)["episode_index"], np.ones(40))
    assert out.episode_stats(1)["index"]["min"].tolist() == [31]
    assert out.episode_stats(1)["episode_index"]["mean"].tolist() == [1.0]


def test_v30_converts_to_v21_with_equal_values(lerobot_fixtures, tmp_path):
    src = open_dataset(lerobot_fixtures / "v30_aloha_video")
    out = open_dataset(merge_datasets([src], tmp_path / "v21", format="v2.1"))
    assert out.version == "v2.1" and not (out.root / "meta" / "stats.json").exists()
    info = json.loads((out.root / "meta" / "info.json").read_text())
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert info["total_videos"] == 6 and info["total_chunks"] == 1
    for e in range(src.num_episodes):
        for key, col in src.episode(e).items():
            np.testing.assert_array_equal(out.episode(e)[key], col, err_msg=key)
        for key in src.video_keys:
            np.testing.assert_array_equal(out.video_frames(key, e), src.video_frames(key, e))  # packets copied
        assert set(out.episode_stats(e)["observation.state"]) == {"min", "max", "mean", "std", "count"}


def test_mirror_time_scale_and_columns_keep_v21(v21, tmp_path):
    src = open_dataset(v21)
    mirrored = mirror_dataset(v21, tmp_path / "mirror", config=MirrorConfig(ratio=1.0, merge=True,
                                                                           camera_map={"top": "left_wrist"})).out
    m = open_dataset(mirrored)
    assert m.version == "v2.1" and m.num_episodes == 6
    for rel in ("data/chunk-000/episode_000000.parquet", "videos/chunk-000/observation.images.top/episode_000001.mp4"):
        assert filecmp.cmp(v21 / rel, mirrored / rel, shallow=False), rel  # originals untouched
    signs = load_sign_map("aloha")
    np.testing.assert_array_equal(m.episode(3)["observation.state"], mirror_arms(src.episode(0)["observation.state"],
                                                                                 signs))
    flipped = src.video_frames("observation.images.left_wrist", 1)[:, :, ::-1]
    assert np.abs(m.video_frames("observation.images.top", 4).astype(int) - flipped).max() <= 8  # wrist -> centre
    assert json.loads((mirrored / "meta" / "episodes.jsonl").read_text().splitlines()[3])["augmentation"] == "mirror"

    fast = open_dataset(time_scale_dataset(v21, tmp_path / "fast",
                                           config=TimeScaleConfig(factor=2, ratio=1.0)).out)
    assert fast.version == "v2.1" and fast.episode_lengths == [20, 28, 16]
    np.testing.assert_array_equal(fast.episode(1)["action"], src.episode(1)["action"][::2])
    np.testing.assert_allclose(fast.episode(1)["timestamp"], np.arange(28) / 50, rtol=0, atol=1e-6)

    labelled = open_dataset(with_columns(
        v21, tmp_path / "adv", {"advantage_indicator": ({"dtype": "bool", "shape": [1], "names": None},
                                                        [np.arange(n) % 2 == 0 for n in LENGTHS])},
        task_fn=lambda task, e, t: f"{task}, Advantage: {'positive' if t % 2 == 0 else 'negative'}"))
    tasks = [json.loads(x)["task"] for x in (labelled.root / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert labelled.version == "v2.1" and sorted(tasks) == sorted(
        f"{t}, Advantage: {s}" for t in ("transfer the cube", "insert the peg") for s in ("positive", "negative"))
    assert labelled.task_of(1) == "transfer the cube, Advantage: negative"
    stats = labelled.episode_stats(0)["advantage_indicator"]
    assert stats["min"].tolist() == [False] and stats["max"].tolist() == [True] and stats["mean"].tolist() == [0.5]


def test_format_override_and_append(v21, tmp_path):
    v30 = open_dataset(time_scale_dataset(v21, tmp_path / "fast30", config=TimeScaleConfig(ratio=1.0),
                                          format="v3.0").out)
    assert v30.version == "v3.0" and (v30.root / "meta" / "stats.json").is_file()
    copy = tmp_path / "grow"
    shutil.copytree(v21, copy, ignore=shutil.ignore_patterns("*.json", "*.safetensors", "*.md", "*.py"),
                    dirs_exist_ok=False)
    shutil.copy2(v21 / "meta" / "info.json", copy / "meta" / "info.json")
    before = {p: (copy / p).read_bytes() for p in _files(copy) if p.startswith(("data/", "videos/"))}
    w = append_dataset(copy)
    w.add_episode_from(open_dataset(v21), 1)
    w.finalize()
    grown = open_dataset(copy)
    assert grown.version == "v2.1" and grown.episode_lengths == [*LENGTHS, 55]
    assert all((copy / p).read_bytes() == b for p, b in before.items())
    lines = (copy / "meta" / "episodes_stats.jsonl").read_text().splitlines()
    assert lines[:3] == (v21 / "meta" / "episodes_stats.jsonl").read_text().splitlines()
    assert json.loads(lines[3])["stats"]["index"]["min"] == [126]


def test_bad_versions_are_one_line_errors(v21, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(v21, bad)
    info = json.loads((bad / "meta" / "info.json").read_text())
    (bad / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v2.5"}))
    with pytest.raises(ValueError, match=r"bad/meta/info.json: unknown codebase_version 'v2.5'"):
        open_dataset(bad)
    with pytest.raises(ValueError, match=r"dataset format 'v4.0': chi0 writes v3.0 or v2.1"):
        select_episodes(v21, [0], tmp_path / "x", format="v4.0")
    assert not (tmp_path / "x").exists()
    (bad / "meta" / "info.json").write_text(json.dumps(info))
    (bad / "meta" / "episodes.jsonl").unlink()
    with pytest.raises(FileNotFoundError, match=r"bad/meta/episodes.jsonl: file not found"):
        open_dataset(bad)


def test_cli_keeps_the_version_and_format_overrides_it(v21, tmp_path, capsys):
    from chi0.cli.main import main

    assert main(["data", "merge", str(v21), str(v21), "--out", str(tmp_path / "m21")]) == 0  # DAgger-style merge
    assert main(["data", "select", str(v21), "--episodes", "1", "--format", "v3.0", "--out", str(tmp_path / "s30")]) == 0
    assert main(["data", "time-scale", str(tmp_path / "s30"), "--ratio", "1", "--format", "v2.1",
                 "--out", str(tmp_path / "t21")]) == 0
    assert main(["data", "mirror", str(v21), "--camera-map", "top=left_wrist", "--out", str(tmp_path / "mir")]) == 0
    got = {name: open_dataset(tmp_path / name) for name in ("m21", "s30", "t21", "mir")}
    assert {k: d.version for k, d in got.items()} == {"m21": "v2.1", "s30": "v3.0", "t21": "v2.1", "mir": "v2.1"}
    assert got["m21"].num_episodes == 6 and got["t21"].episode_lengths == [28]
    np.testing.assert_array_equal(got["t21"].episode(0)["action"], open_dataset(v21).episode(1)["action"][::2])
    assert json.loads((tmp_path / "m21.result.json").read_text())["format"] == "v2.1"
    assert json.loads((tmp_path / "t21.time_scale.json").read_text())["format"] == "v2.1"
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["data", "select", str(v21), "--episodes", "0", "--format", "v4.0", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2 and "invalid choice: 'v4.0'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_dagger_recording_resumed_into_a_v21_dataset_stays_v21(v21, tmp_path):
    from chi0.dagger.recorder import EpisodeRecorder

    root = tmp_path / "demos"
    select_episodes(v21, [0, 2], root)
    src = open_dataset(v21)
    feats = {k: v for k, v in src.features.items() if k not in DEFAULT_FEATURES}
    rec = EpisodeRecorder(root, fps=50, features=feats)
    for t in range(12):
        rec.add_frame({**_frame(5, t), "task": "recover the cube"})
    assert rec.save({"intervention_frames": 12}) == 12
    ds = open_dataset(root)
    assert ds.version == "v2.1" and ds.episode_lengths == [40, 31, 12] and ds.tasks[-1] == "recover the cube"
    assert (root / "videos" / "chunk-000" / "observation.images.top" / "episode_000002.mp4").is_file()
    assert json.loads((root / "meta" / "episodes.jsonl").read_text().splitlines()[2])["intervention_frames"] == 12


def test_a_stale_stats_json_beside_v21_is_ignored_as_lerobot_does(v21, tmp_path):
    root = tmp_path / "with_stats"
    select_episodes(v21, [0, 1, 2], root)
    truth = open_dataset(root).stats["observation.state"]["mean"]
    (root / "meta" / "stats.json").write_text(json.dumps({"observation.state": {"mean": [0.0] * 14}}))
    np.testing.assert_array_equal(open_dataset(root).stats["observation.state"]["mean"], truth)
    w = append_dataset(root)
    w.add_episode_from(open_dataset(v21), 0)
    w.finalize()
    assert not (root / "meta" / "stats.json").exists()
