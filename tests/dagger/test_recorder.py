"""The crash-safe recorder: save/discard semantics, resume, and survival of SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from chi0.dagger.recorder import EpisodeRecorder, features_from_observation
from chi0.data import open_dataset


def _obs(t: int, e: int) -> dict:
    img = np.full((8, 8, 3), (e * 20 + t) % 256, np.uint8)
    return {"observation.state": np.full(14, e + t / 100, np.float32), "observation.images.top": img,
            "task": "demo"}


def test_save_discard_and_resume(tmp_path):
    feats = features_from_observation(_obs(0, 0), 14, image_dtype="image")
    assert feats["intervention"] == {"dtype": "int64", "shape": [1], "names": None}
    root = tmp_path / "rec"
    rec = EpisodeRecorder(root, fps=50, features=feats)
    for e, n in enumerate((5, 3, 4)):
        for t in range(n):
            rec.add_frame({**_obs(t, e), "action": np.zeros(14, np.float32), "intervention": t % 2})
        if e == 1:
            assert rec.discard() == 3
        else:
            rec.save({"success": e == 0})
    assert rec.saved_episodes == 2 and rec.discarded_episodes == 1
    ds = open_dataset(root)
    assert ds.episode_lengths == [5, 4]
    np.testing.assert_array_equal(ds.episode(0)["intervention"], [0, 1, 0, 1, 0])
    # a new recorder on the same folder resumes (appends)
    rec2 = EpisodeRecorder(root, fps=50, features=feats)
    rec2.add_frame({**_obs(0, 9), "action": np.zeros(14, np.float32), "intervention": 1})
    rec2.save()
    assert open_dataset(root).episode_lengths == [5, 4, 1]
    with pytest.raises(ValueError, match="fps"):
        EpisodeRecorder(root, fps=30, features=feats)
    with pytest.raises(KeyError, match="intervention"):
        rec2.add_frame({**_obs(0, 0), "action": np.zeros(14, np.float32)})


CHILD = textwrap.dedent("""
    import sys, numpy as np
    from chi0.dagger.recorder import EpisodeRecorder, features_from_observation
    root = sys.argv[1]
    obs = {"observation.state": np.zeros(14, np.float32), "observation.images.top": np.zeros((16, 16, 3), np.uint8)}
    rec = EpisodeRecorder(root, fps=50, features=features_from_observation(obs, 14, image_dtype="video"))
    e = 0
    while True:
        for t in range(20 + e % 7):
            img = np.full((16, 16, 3), (e * 10) % 256, np.uint8)
            rec.add_frame({"observation.state": np.full(14, e, np.float32), "observation.images.top": img,
                           "action": np.full(14, t, np.float32), "intervention": int(t >= 10), "task": "demo"})
        rec.save({"success": True})
        print("saved", e, flush=True)
        e += 1
""")


@pytest.mark.parametrize("kill_after", [2, 4])
def test_sigkill_leaves_every_finished_episode(tmp_path, kill_after):
    root = tmp_path / "crash"
    env = {**os.environ, "CHI0_NO_PROGRESS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(root)], stdout=subprocess.PIPE, text=True, env=env)
    saved = -1
    try:
        while saved < kill_after - 1:
            line = proc.stdout.readline()
            assert line, f"child died early (rc={proc.poll()})"
            saved = int(line.split()[1])
        # land somewhere inside the next episode's recording or its save
        time.sleep(0.01 + 0.05 * (kill_after % 3))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        # drain what it printed before dying
        # (only complete "saved N" lines: a kill can cut the last one short)
        for line in proc.stdout.read().split("\n")[:-1]:  # the part after the last newline is unfinished
            parts = line.split()
            if len(parts) == 2 and parts[0] == "saved" and parts[1].isdigit():
                saved = int(parts[1])
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    ds = open_dataset(root)
    assert saved + 1 <= ds.num_episodes <= saved + 2  # every reported save is there (+1 if killed after finalize)
    for e in range(ds.num_episodes):
        ep = ds.episode(e)
        assert len(ep["action"]) == 20 + e % 7
        np.testing.assert_array_equal(ep["observation.state"][:, 0], e)
        np.testing.assert_array_equal(ep["intervention"], (np.arange(20 + e % 7) >= 10).astype(np.int64))
        frames = ds.video_frames("observation.images.top", e)
        assert abs(float(frames.mean()) - (e * 10) % 256) < 3
    # the recording can go on after the crash
    rec = EpisodeRecorder(root, fps=50, features=ds.features and {k: v for k, v in ds.features.items()
                                                                   if k in ("observation.state",
                                                                            "observation.images.top",
                                                                            "action", "intervention")})
    assert rec.saved_episodes == 0


def test_recorder_restores_a_dataset_killed_mid_swap(tmp_path):
    feats = features_from_observation(_obs(0, 0), 14, image_dtype="image")
    root = tmp_path / "rec"
    rec = EpisodeRecorder(root, fps=50, features=feats)
    rec.add_frame({**_obs(0, 0), "action": np.zeros(14, np.float32), "intervention": 0})
    rec.save()
    os.replace(root, tmp_path / ".old-rec.12345")  # the state between atomic_dir's two renames
    rec2 = EpisodeRecorder(root, fps=50, features=feats)
    assert open_dataset(root).num_episodes == 1 and rec2.saved_episodes == 0
