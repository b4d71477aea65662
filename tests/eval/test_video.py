"""`chi0 eval sim --video K`: the first K trials rendered to MP4 files beside the records."""

from __future__ import annotations

import importlib.util

import av
import pytest

from chi0.eval.records import read_records
from chi0.eval.sim import SimTrialConfig, run_sim_trials

from .test_sim import HoldPolicy

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="needs MuJoCo (chi0[sim])")


def test_first_k_trials_are_filmed_next_to_the_records(tmp_path):
    out = tmp_path / "trials.jsonl"
    run_sim_trials(HoldPolicy(), out, SimTrialConfig(task="transfer_cube", buffer="sync", trials=3, seed=5,
                                                     max_steps=20, video=2, variant="hold"))
    records = read_records(out)
    videos = sorted(tmp_path.glob("*.mp4"))
    assert [v.name for v in videos] == ["trials.hold.seed5.mp4", "trials.hold.seed6.mp4"]
    assert [r.extra.get("video") for r in records] == [str(videos[0]), str(videos[1]), None]
    with av.open(str(videos[0])) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        rate = c.streams.video[0].average_rate
    assert len(frames) == records[0].extra["steps"] + 1  # the reset plus every control tick
    assert frames[0].shape == (240, 320, 3) and float(rate) == 50.0
    assert frames[0].std() > 5  # a rendered scene, not a blank frame
    assert not list(tmp_path.glob(".*.tmp*"))  # temporary files moved into place


def test_negative_video_count_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="video"):
        run_sim_trials(HoldPolicy(), tmp_path / "r.jsonl", SimTrialConfig(video=-1))


def test_gif_clips_film_every_nth_tick_at_the_asked_size(tmp_path):
    from PIL import Image

    out = tmp_path / "trials.jsonl"
    run_sim_trials(HoldPolicy(), out, SimTrialConfig(task="transfer_cube", buffer="sync", trials=1, seed=5,
                                                     max_steps=18, video=1, variant="hold", video_format="gif",
                                                     video_size=(48, 64), video_every=4))
    record = read_records(out)[0]
    assert record.extra["video"].endswith("trials.hold.seed5.gif")
    with Image.open(record.extra["video"]) as im:
        assert im.format == "GIF" and im.size == (64, 48)
        assert im.n_frames == 1 + 18 // 4  # the reset, then ticks 4, 8, 12, 16
        assert im.info["duration"] == 80  # 50 Hz / 4: real time
    assert not list(tmp_path.glob(".*.tmp*"))


def test_unknown_video_format_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="video format 'webm'"):
        run_sim_trials(HoldPolicy(), tmp_path / "r.jsonl", SimTrialConfig(task="transfer_cube", trials=1, max_steps=2,
                                                                          video=1, video_format="webm"))
