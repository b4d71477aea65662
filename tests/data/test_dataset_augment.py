"""Dataset-level mirror and time-scale through the real data layer."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.data import open_dataset
from chi0.data.augment import (
    MirrorConfig,
    TimeScaleConfig,
    choose_episodes,
    load_sign_map,
    mirror_arms,
    mirror_dataset,
    time_scale_dataset,
    time_scale_episode,
    time_scale_indices,
)

from .augment_data import LENGTHS

CAMS = ("observation.images.top", "observation.images.left_wrist", "observation.images.right_wrist")


def _frames(ds, e, key):
    start = int(sum(ds.episode_lengths[:e]))
    return np.stack([ds.image(key, start + t) for t in range(ds.episode_lengths[e])])


def test_mirror_twice_gives_back_original_images_exact(image_dataset, tmp_path):
    once = mirror_dataset(image_dataset, tmp_path / "m1").out
    twice = mirror_dataset(once, tmp_path / "m2").out
    src, m1, m2 = open_dataset(image_dataset), open_dataset(once), open_dataset(twice)
    assert m2.episode_lengths == src.episode_lengths == list(LENGTHS)
    signs = load_sign_map("aloha")
    for e in range(src.num_episodes):
        for key in ("observation.state", "action"):
            np.testing.assert_array_equal(m2.episode(e)[key], src.episode(e)[key])
            np.testing.assert_array_equal(m1.episode(e)[key], mirror_arms(src.episode(e)[key], signs))
        for key in CAMS:
            np.testing.assert_array_equal(_frames(m2, e, key), _frames(src, e, key))
        # once: the left wrist stream is the flipped right wrist stream, the top camera only flipped
        np.testing.assert_array_equal(_frames(m1, e, CAMS[1]), _frames(src, e, CAMS[2])[:, :, ::-1])
        np.testing.assert_array_equal(_frames(m1, e, CAMS[0]), _frames(src, e, CAMS[0])[:, :, ::-1])
    # stats were recomputed for the mirrored data, not copied
    np.testing.assert_allclose(m1.stats["action"]["mean"],
                               mirror_arms(np.concatenate([src.episode(e)["action"] for e in range(3)]),
                                           signs).mean(0), rtol=1e-5, atol=1e-6)


def test_mirror_twice_video_within_codec_tolerance(video_dataset, tmp_path):
    once = mirror_dataset(video_dataset, tmp_path / "m1").out
    twice = mirror_dataset(once, tmp_path / "m2").out
    src, m2 = open_dataset(video_dataset), open_dataset(twice)
    for e in range(src.num_episodes):
        np.testing.assert_array_equal(m2.episode(e)["action"], src.episode(e)["action"])
        for key in CAMS:
            a = src.video_frames(key, e).astype(np.int16)
            b = m2.video_frames(key, e).astype(np.int16)
            assert np.abs(a - b).mean() < 4.0, key  # two lossy re-encodes of smooth content


def test_mirror_ratio_and_merge(image_dataset, tmp_path):
    res = mirror_dataset(image_dataset, tmp_path / "mm", config=MirrorConfig(ratio=0.34, merge=True, seed=3))
    ds = open_dataset(res.out)
    assert len(res.source_episodes) == 1
    assert ds.num_episodes == 4
    (e,) = res.source_episodes
    src = open_dataset(image_dataset)
    np.testing.assert_array_equal(ds.episode(3)["action"], mirror_arms(src.episode(e)["action"],
                                                                       load_sign_map("aloha")))
    np.testing.assert_array_equal(ds.episode(0)["action"], src.episode(0)["action"])
    assert ds.episode_info(3)["augmentation"] == "mirror"
    assert (tmp_path / "mm.mirror.json").is_file()


def test_mirror_bad_inputs(image_dataset, tmp_path):
    with pytest.raises(KeyError, match="not in the dataset"):
        mirror_dataset(image_dataset, tmp_path / "x", config=MirrorConfig(camera_map={"nope": "top"}))
    with pytest.raises(ValueError, match="expected 7"):
        mirror_dataset(image_dataset, tmp_path / "x", config=MirrorConfig(signs=[1, 1]))
    mirror_dataset(image_dataset, tmp_path / "y")
    with pytest.raises(FileExistsError, match="already exists"):
        mirror_dataset(image_dataset, tmp_path / "y")


def test_time_scale_indices_and_episode_clock():
    np.testing.assert_array_equal(time_scale_indices(7, 2), [0, 2, 4, 6])
    np.testing.assert_array_equal(time_scale_indices(9, 3), [0, 3, 6])
    ep = {"action": np.arange(10.0)[:, None], "stage_index": np.r_[[0] * 5, [1] * 5]}
    out = time_scale_episode(ep, 3, fps=50)
    np.testing.assert_array_equal(out["action"][:, 0], [0, 3, 6, 9])
    np.testing.assert_array_equal(out["stage_index"], [0, 0, 1, 1])
    np.testing.assert_allclose(out["timestamp"], np.arange(4) / 50)
    for bad in (1, 0, -2, 2.5):
        with pytest.raises(ValueError, match="integer >= 2"):
            time_scale_indices(10, bad)


def test_choose_episodes_fraction():
    assert len(choose_episodes(10, 0.3)) == 3
    assert choose_episodes(10, 1.0) == list(range(10))
    assert choose_episodes(10, 0.0) == []
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        choose_episodes(10, 1.5)


def test_time_scale_dataset_lengths_timestamps_and_stage_columns(image_dataset, tmp_path):
    res = time_scale_dataset(image_dataset, tmp_path / "ts",
                             config=TimeScaleConfig(factor=2, ratio=1.0))
    src, ds = open_dataset(image_dataset), open_dataset(res.out)
    assert ds.episode_lengths == [len(range(0, n, 2)) for n in LENGTHS]
    assert ds.fps == src.fps
    for e in range(3):
        ep, orig = ds.episode(e), src.episode(e)
        np.testing.assert_allclose(ep["timestamp"], np.arange(len(ep["timestamp"])) / src.fps, atol=1e-6)
        np.testing.assert_array_equal(ep["frame_index"], np.arange(len(ep["frame_index"])))
        np.testing.assert_array_equal(ep["action"], orig["action"][::2])
        np.testing.assert_array_equal(ep["stage_index"], orig["stage_index"][::2])
        np.testing.assert_array_equal(ep["progress_gt"], orig["progress_gt"][::2])
        assert np.all(np.diff(ep["stage_index"]) >= 0)
        start = int(sum(ds.episode_lengths[:e]))
        np.testing.assert_array_equal(ds.image(CAMS[0], start + 1),
                                      src.image(CAMS[0], int(sum(src.episode_lengths[:e])) + 2))


def test_time_scale_merge_keeps_originals(image_dataset, tmp_path):
    res = time_scale_dataset(image_dataset, tmp_path / "tsm",
                             config=TimeScaleConfig(factor=3, ratio=0.67, merge=True, seed=1))
    ds = open_dataset(res.out)
    assert ds.num_episodes == 3 + 2
    assert ds.episode_lengths[:3] == list(LENGTHS)
    assert ds.episode_lengths[3:] == [len(range(0, LENGTHS[e], 3)) for e in res.source_episodes]
    assert ds.episode_info(4)["time_scale_factor"] == 3


def test_time_scale_bad_factor(image_dataset, tmp_path):
    with pytest.raises(ValueError, match="integer >= 2"):
        time_scale_dataset(image_dataset, tmp_path / "bad", config=TimeScaleConfig(factor=1))


def test_mirror_environment_state_modes(tmp_path):
    from chi0.data.augment import mirror_poses

    from .augment_data import make_dataset

    src_root = make_dataset(tmp_path / "env", cameras=("top",), env_dim=7, lengths=(4, 3))
    src = open_dataset(src_root)
    poses = mirror_dataset(src_root, tmp_path / "poses", config=MirrorConfig(environment_state="poses")).out
    np.testing.assert_array_equal(open_dataset(poses).episode(1)["observation.environment_state"],
                                  mirror_poses(src.episode(1)["observation.environment_state"]))
    kept = mirror_dataset(src_root, tmp_path / "keep").out
    np.testing.assert_array_equal(open_dataset(kept).episode(0)["observation.environment_state"],
                                  src.episode(0)["observation.environment_state"])
    dropped = mirror_dataset(src_root, tmp_path / "drop", config=MirrorConfig(environment_state="drop")).out
    assert "observation.environment_state" not in open_dataset(dropped).features
    with pytest.raises(ValueError, match="expected one of"):
        mirror_dataset(src_root, tmp_path / "bad", config=MirrorConfig(environment_state="flip"))


def test_mirror_environment_state_custom_layout(tmp_path):
    """A layout only its task knows (the towel's 15-float descriptor): 'poses' refuses it up front,
    naming the file, before anything is written; 'custom' applies the caller's map, held to its shape."""
    from .augment_data import make_dataset

    src_root = make_dataset(tmp_path / "env15", cameras=("top",), env_dim=15, lengths=(4, 3))
    src = open_dataset(src_root)
    with pytest.raises(ValueError, match=r"env15.*15 values.*custom"):
        mirror_dataset(src_root, tmp_path / "poses", config=MirrorConfig(environment_state="poses"))
    assert not (tmp_path / "poses").exists()
    flip = np.r_[-np.ones(3), np.ones(12)].astype(np.float32)
    out = mirror_dataset(src_root, tmp_path / "custom", config=MirrorConfig(
        environment_state="custom", environment_state_mirror=lambda rows: rows * flip)).out
    np.testing.assert_array_equal(open_dataset(out).episode(1)["observation.environment_state"],
                                  src.episode(1)["observation.environment_state"] * flip)
    with pytest.raises(ValueError, match="needs environment_state_mirror"):
        MirrorConfig(environment_state="custom")
    with pytest.raises(ValueError, match="only 'custom'"):
        MirrorConfig(environment_state="poses", environment_state_mirror=lambda rows: rows)
    with pytest.raises(ValueError, match=r"shape \(4, 15\) into \(4, 14\)"):
        mirror_dataset(src_root, tmp_path / "bad", config=MirrorConfig(
            environment_state="custom", environment_state_mirror=lambda rows: rows[:, 1:]))
    assert not (tmp_path / "bad").exists()


def test_augmented_episodes_keep_invariant_episode_facts(image_dataset, tmp_path):
    res = time_scale_dataset(image_dataset, tmp_path / "facts", config=TimeScaleConfig(ratio=1.0))
    ds = open_dataset(res.out)
    info = ds.episode_info(0)
    assert bool(info["success"]) is True and info["source_episode"] == 0
