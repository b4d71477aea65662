"""Every LeRobot-written fixture opens and every value matches the formula in its README."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from chi0.data import ChunkDataset, open_dataset

VIDEO_FIXTURES = ["v30_aloha_video", "v21_aloha_video"]
ALL = [*VIDEO_FIXTURES, "v30_state_only"]
VIDEO_TOL = 6  # /255, lossy AV1 yuv420p (LeRobot itself saw up to 4)


def aloha_state(ep: int, t: int) -> np.ndarray:
    return (ep * 100 + t + np.arange(14) / 100).astype(np.float32)


def aloha_action(ep: int, t: int) -> np.ndarray:
    return (-(ep * 100 + t) - np.arange(14) / 100).astype(np.float32)


def push_state(ep: int, t: int) -> np.ndarray:
    return (ep * 10 + t * 0.5 + np.arange(7)).astype(np.float32)


@pytest.mark.parametrize("name", ALL)
def test_fixture_opens_with_exact_values(lerobot_fixtures, name):
    ds = open_dataset(lerobot_fixtures / name)
    aloha = name != "v30_state_only"
    assert ds.version == ("v2.1" if name.startswith("v21") else "v3.0")
    assert ds.fps == (50 if aloha else 30)
    assert ds.episode_lengths == ([40, 55, 31] if aloha else [20, 25])
    assert ds.num_frames == sum(ds.episode_lengths) and len(ds) == ds.num_frames
    assert ds.tasks == (["transfer the cube", "insert the peg"] if aloha else ["push"])
    ep_tasks = ["transfer the cube", "insert the peg", "transfer the cube"] if aloha else ["push", "push"]
    g = 0
    for ep, n in enumerate(ds.episode_lengths):
        arrs = ds.episode(ep)
        t = np.arange(n)
        exp_state = np.stack([aloha_state(ep, i) if aloha else push_state(ep, i) for i in t])
        exp_action = np.stack([aloha_action(ep, i) for i in t]) if aloha else exp_state + np.float32(0.25)
        np.testing.assert_array_equal(arrs["observation.state"], exp_state)
        np.testing.assert_array_equal(arrs["action"], exp_action)
        np.testing.assert_array_equal(arrs["frame_index"], t)
        np.testing.assert_array_equal(arrs["episode_index"], np.full(n, ep))
        np.testing.assert_array_equal(arrs["index"], np.arange(g, g + n))
        np.testing.assert_array_equal(arrs["timestamp"], (t / ds.fps).astype(np.float32))
        assert ds.episode_info(ep)["tasks"] == [ep_tasks[ep]]
        f = ds.frame(g + n - 1)
        assert f["task"] == ep_tasks[ep] and int(f["frame_index"]) == n - 1 and int(f["episode_index"]) == ep
        g += n
    assert set(ds.stats) >= {"observation.state", "action"}
    np.testing.assert_allclose(ds.stats["observation.state"]["min"], ds.episode(0)["observation.state"].min(0))


@pytest.mark.parametrize("name", VIDEO_FIXTURES)
def test_fixture_video_pixels_match_formula(lerobot_fixtures, name):
    ds = open_dataset(lerobot_fixtures / name)
    assert ds.video_keys == ["observation.images.top", "observation.images.left_wrist"]
    for ep, n in enumerate(ds.episode_lengths):
        t = np.arange(n)
        top = ds.video_frames("observation.images.top", ep).astype(int)
        wrist = ds.video_frames("observation.images.left_wrist", ep).astype(int)
        assert top.shape == (n, 48, 64, 3)
        exp_top = np.stack([(5 * t) % 256, np.full(n, 40 * ep), np.full(n, 128)], -1)[:, None, None, :]
        exp_wrist = np.stack([np.full(n, 128), (5 * t) % 256, np.full(n, 40 * ep)], -1)[:, None, None, :]
        assert np.abs(top - exp_top).max() <= VIDEO_TOL
        assert np.abs(wrist - exp_wrist).max() <= VIDEO_TOL
    # single-frame random access (seek inside the shared mp4) returns the same frame as sequential decoding
    seq = ds.video_frames("observation.images.top", 1)
    for t in (0, 27, 54):
        np.testing.assert_array_equal(ds.frame(40 + t)["observation.images.top"], seq[t])


@pytest.mark.parametrize("name", ALL)
def test_chunk_dataset_matches_lerobot_items(lerobot_fixtures, name):
    root = lerobot_fixtures / name
    expected = load_file(root / "expected_items.safetensors")
    n_obs = 2 if name == "v30_state_only" else 3
    cd = ChunkDataset(root, chunk_length=10, n_obs_steps=n_obs)
    items = sorted({int(k.split("/")[0][4:]) for k in expected})
    assert items
    for i in items:
        got = cd[i]
        keys = [k for k in expected if k.startswith(f"item{i}/")]
        for k in keys:
            key = k.split("/", 1)[1]
            want = expected[k]
            assert key in got, key
            value = got[key]
            assert tuple(value.shape) == tuple(want.shape), (i, key)
            if key.startswith("observation.images."):
                assert value.dtype == torch.float32
                assert (value - want).abs().max().item() <= 1.5 / 255, (i, key)
            else:
                assert torch.equal(value.to(want.dtype), want), (i, key, value, want)
        assert got["task"] == ("push" if name == "v30_state_only" else
                               ["transfer the cube", "insert the peg"][int(got["task_index"])])
