"""Collection to a LeRobot v3.0 dataset, open-loop replay, the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chi0.sim import NUM_STAGES, replay_dataset
from chi0.sim.collect import CollectConfig, collect

data = pytest.importorskip("chi0.data")


def test_collect_state_dataset_opens_and_replays(tmp_path: Path) -> None:
    out = tmp_path / "tc"
    res = collect(out, CollectConfig(task="transfer_cube", episodes=2, seed=5))
    assert res["episodes"] == 2 and res["success_rate"] == 1.0
    ds = data.open_dataset(out)
    assert ds.num_episodes == 2 and ds.fps == 50
    for key in ("observation.state", "observation.environment_state", "action", "stage_index",
                "stage_progress_gt", "progress_gt"):
        assert key in ds.features
    ep = ds.episode(1)
    assert ep["action"].shape == (ds.episode_lengths[1], 14)
    stages = ep["stage_index"]
    assert np.all(np.diff(stages) >= 0) and stages[0] == 0 and stages[-1] == NUM_STAGES["transfer_cube"] - 1
    assert np.all(np.diff(ep["stage_progress_gt"]) > 0)  # monotonic progress on a clean demo
    assert ep["stage_progress_gt"][0] == 0 and ep["progress_gt"][-1] == pytest.approx(1.0)
    info = ds.episode_info(1)
    assert info["success"] and info["score"] == 100 and info["seed"] == 6 and info["sim_task"] == "transfer_cube"
    assert len(info["sim_initial_qpos"]) == 23
    assert (out / "meta" / "chi0_collect.json").is_file()
    rep = replay_dataset(out)
    assert rep["replayed"] == 2 and rep["succeeded"] == 2 and rep["failed_episodes"] == []
    # corrupt the recorded actions: replay must notice (open loop, no feedback)
    assert not _replay_with_offset(ds, 1)


def _replay_with_offset(ds, e: int) -> bool:
    from chi0.sim.replay import initial_state_of, replay_actions

    actions = ds.episode(e)["action"].copy()
    actions[:, 7] += 0.25  # right waist: the picker misses the cube
    return replay_actions("transfer_cube", initial_state_of(ds.episode_info(e)), actions)["success"]


def test_collect_pixels_parallel_with_failure_states(tmp_path: Path) -> None:
    out = tmp_path / "px"
    cfg = CollectConfig(task="insertion", episodes=2, obs="pixels", image_size=(48, 64), workers=2,
                        failure_state="all", max_steps=60, seed=1)
    res = collect(out, cfg)
    ds = data.open_dataset(out)
    assert ds.camera_keys == ["observation.images.top"]
    frame = ds.frame(3)
    assert frame["observation.images.top"].shape == (48, 64, 3)
    assert [ds.episode_info(e)["sim_failure_state"] for e in range(2)] == ["peg_dropped", "socket_dropped"]
    assert res["episodes_written"] == 2
    # the same config simulated in one process gives the same data
    serial = collect(tmp_path / "px1", CollectConfig(**{**cfg.__dict__, "workers": 1, "obs": "state"}))
    ds1 = data.open_dataset(serial["dataset"])
    np.testing.assert_array_equal(ds1.episode(1)["action"], ds.episode(1)["action"])


def test_cli_collect_and_replay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from chi0.cli.main import main

    out = tmp_path / "cli"
    assert main(["sim", "collect", "--task", "transfer_cube_mirrored", "--episodes", "1", "--workers", "1",
                 "--out", str(out)]) == 0
    assert "sim collect:" in capsys.readouterr().out
    assert main(["sim", "replay", str(out), "--json-out", str(tmp_path / "r.json")]) == 0
    assert "succeeded=1" in capsys.readouterr().out
    assert main(["sim", "collect", "--failure-state", "nope", "--out", str(tmp_path / "x")]) == 1
    assert "unknown failure state" in capsys.readouterr().err


def test_pixel_dataset_records_whether_it_is_privileged(tmp_path: Path) -> None:
    base = dict(task="transfer_cube", episodes=1, obs="pixels", image_size=(24, 32), max_steps=20,
                video_codec="h264")
    plain = collect(tmp_path / "plain", CollectConfig(**base))
    ds = data.open_dataset(plain["dataset"])
    assert "observation.environment_state" not in ds.features
    assert ds.episode_info(0)["sim_privileged"] is False and plain["privileged"] is False
    priv = collect(tmp_path / "priv", CollectConfig(**base, privileged=True))
    ds = data.open_dataset(priv["dataset"])
    assert "observation.environment_state" in ds.features
    assert ds.episode_info(0)["sim_privileged"] is True and priv["privileged"] is True


def test_a_diverged_episode_ends_where_the_physics_blew_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """MuJoCo resets a blown-up state to the model's defaults; the recorded episode stops at the blow-up (no
    frames of the reset scene, no "extra steps after success") and says it diverged."""
    from chi0.sim.collect import run_episode
    from chi0.sim.env import AlohaSimEnv

    step = AlohaSimEnv.step

    def blow_up_at_step_5(self, action):
        if self.step_count == 5:
            self.data.qvel[0] = np.inf
        return step(self, action)

    monkeypatch.setattr(AlohaSimEnv, "step", blow_up_at_step_5)
    ep = run_episode(CollectConfig(task="transfer_cube", seed=0, extra_steps_after_success=20), 0)
    assert ep["info"]["sim_diverged"] and not ep["info"]["success"]
    assert len(ep["arrays"]["action"]) == 6  # the frames before the blow-up and the step that blew up
