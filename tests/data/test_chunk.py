"""ChunkDataset: padding at episode ends, history, extra columns, cache bound, DataLoader workers."""

from __future__ import annotations

import numpy as np
import torch

from chi0.data import ChunkDataset, compute_stats, open_dataset

from .conftest import LENGTHS, action, state, wrist


def test_item_contents_and_padding(synthetic):
    cd = ChunkDataset(synthetic, chunk_length=5, n_obs_steps=2)
    assert len(cd) == sum(LENGTHS)
    g = LENGTHS[0] - 2  # second-to-last frame of episode 0
    item = cd[g]
    np.testing.assert_array_equal(item["observation.state"].numpy(), np.stack([state(0, g - 1), state(0, g)]))
    assert item["observation.state_is_pad"].tolist() == [False, False]
    exp = np.stack([action(0, min(t, LENGTHS[0] - 1)) for t in range(g, g + 5)])
    np.testing.assert_array_equal(item["action"].numpy(), exp)
    assert item["action_is_pad"].tolist() == [False, False, True, True, True]
    first = cd[LENGTHS[0]]  # first frame of episode 1: history clamps to it
    np.testing.assert_array_equal(first["observation.state"].numpy(), np.stack([state(1, 0), state(1, 0)]))
    assert first["observation.state_is_pad"].tolist() == [True, False]
    assert first["task"] == "place" and int(first["episode_index"]) == 1 and int(first["frame_index"]) == 0
    # images: float32 CHW in [0, 1]; PNG image exact
    wr = item["observation.images.wrist"]
    assert wr.dtype == torch.float32 and tuple(wr.shape) == (3, 16, 24)
    np.testing.assert_allclose(wr.numpy(), wrist(0, g).transpose(2, 0, 1) / 255.0, atol=1e-7)
    assert item["observation.images.top"].shape == (3, 16, 24)
    # extra scalar columns come along
    assert int(item["stage_index"]) == g // 4 and bool(item["advantage_indicator"]) == bool(g % 2)


def test_single_step_observation_and_episode_subset(synthetic):
    cd = ChunkDataset(synthetic, chunk_length=3, episodes=[2], camera_keys=[])
    assert len(cd) == LENGTHS[2]
    item = cd[0]
    assert tuple(item["observation.state"].shape) == (4,) and "observation.state_is_pad" not in item
    assert int(item["episode_index"]) == 2 and not any(k.startswith("observation.images") for k in item)


def test_cache_is_bounded_and_frames_identical(synthetic):
    ds = open_dataset(synthetic)
    small = ChunkDataset(ds, 4, cache_mb=16 * 24 * 3 * 12 / 2**20)  # room for ~one episode of one camera
    rng = np.random.default_rng(0)
    for k in rng.integers(0, len(small), 40):
        e, t = ds.locate(int(k))
        want = ds.video_frames("observation.images.top", e, [t])[0].transpose(2, 0, 1) / 255.0
        np.testing.assert_allclose(small[int(k)]["observation.images.top"].numpy(), want, atol=1e-7)
        assert small.cache.bytes <= small.cache.max_bytes


def test_dataloader_with_workers(synthetic):
    cd = ChunkDataset(synthetic, chunk_length=4)
    loader = torch.utils.data.DataLoader(cd, batch_size=8, shuffle=True, num_workers=2,
                                         generator=torch.Generator().manual_seed(0))
    seen = []
    for batch in loader:
        assert batch["action"].shape[1:] == (4, 3) and batch["action_is_pad"].dtype == torch.bool
        assert len(batch["task"]) == batch["action"].shape[0]
        seen.extend(batch["index"].tolist())
    assert sorted(seen) == list(range(sum(LENGTHS)))


def test_compute_stats_exact(synthetic):
    ds = open_dataset(synthetic)
    st = compute_stats(ds, features=["action", "observation.images.top"])
    a = ds.columns()["action"].astype(np.float64)
    np.testing.assert_allclose(st["action"]["q01"], np.quantile(a, 0.01, axis=0))
    np.testing.assert_allclose(st["action"]["q99"], np.quantile(a, 0.99, axis=0))
    assert np.asarray(st["observation.images.top"]["mean"]).shape == (3, 1, 1)
    assert set(st["action"]) >= {"mean", "std", "min", "max", "q01", "q99", "count"}


def test_disk_cache_identical_and_reused(synthetic, tmp_path):
    mem = ChunkDataset(synthetic, 4)
    disk = ChunkDataset(synthetic, 4, cache_dir=tmp_path / "cache")
    for k in (0, 5, LENGTHS[0] + 3, len(mem) - 1):
        assert torch.equal(mem[k]["observation.images.top"], disk[k]["observation.images.top"])
    again = ChunkDataset(synthetic, 4, cache_dir=tmp_path / "cache")  # a new process would see the same files
    again[0]
    assert again.cache.hits == 1 and again.cache.misses == 0


def test_disk_cache_removes_what_a_killed_run_left(synthetic, tmp_path, caplog):
    """A run SIGKILLed while creating the frame memmap leaves a `.tmp-*` file the size of every
    decoded frame; the next run proves its owner dead and removes it, and says so."""
    import logging
    import signal
    import subprocess
    import sys

    cache = tmp_path / "cache"
    child = (
        "import os, signal, sys, numpy as np\n"
        "from chi0.data import ChunkDataset\n"
        "real = np.lib.format.open_memmap\n"
        "def killed(path, *a, **k):\n"
        "    real(path, *a, **k).flush()\n"
        "    os.kill(os.getpid(), signal.SIGKILL)  # killed with the temporary file on disk\n"
        "np.lib.format.open_memmap = killed\n"
        "ChunkDataset(sys.argv[1], 4, cache_dir=sys.argv[2])\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", child, str(synthetic), str(cache)], stderr=subprocess.PIPE)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGKILL, err.decode()[-500:]
    left = [p for p in cache.rglob("*") if ".tmp" in p.name]
    assert left, "the killed run left no temporary file (the test would prove nothing)"
    with caplog.at_level(logging.WARNING, logger="chi0.utils.atomic"):
        again = ChunkDataset(synthetic, 4, cache_dir=cache)
    assert again[0]["observation.images.top"].shape[0] == 3
    assert not [p for p in cache.rglob("*") if ".tmp" in p.name]
    assert any("left by a killed run" in r.getMessage() and f"process {proc.pid} " in r.getMessage()
               for r in caplog.records)
