"""DAgger collection on the real simulated benchmark (state observations for speed)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from chi0.dagger import DaggerCollectConfig, DetectorConfig, collect
from chi0.data import open_dataset
from chi0.policy import PolicyMetadata
from chi0.recipe.parts import make_deploy_runner


class HoldPolicy:
    """A policy that never makes progress: every chunk holds the current joint state."""

    def __init__(self, action_dim: int = 14) -> None:
        self.metadata = PolicyMetadata(action_dim=action_dim, chunk_length=10, control_rate_hz=50.0, state_dim=14)

    def predict_chunk(self, observation, *, prefix=None, delay=0, indicator=None):
        state = np.asarray(observation["observation.state"], np.float32)
        return np.tile(state[: self.metadata.action_dim], (10, 1))


def test_heuristic_dagger_records_expert_recoveries_from_failure_states(tmp_path):
    cfg = DaggerCollectConfig(task="transfer_cube", mode="heuristic", episodes=2, obs="state", seed=3,
                        failure_states=("cube_dropped", "missed_grasp"))
    res = collect(tmp_path / "h", cfg)
    ds = open_dataset(tmp_path / "h")
    assert ds.num_episodes == res.episodes_saved == res.expert_successes >= 1
    assert res.episodes_saved + res.episodes_discarded == 2  # failed recoveries are not kept
    assert res.failure_states == {"cube_dropped": 1, "missed_grasp": 1}
    for e in range(ds.num_episodes):
        info = ds.episode_info(e)
        assert info["failure_state"] in ("cube_dropped", "missed_grasp")
        assert info["success"] and info["expert_success"]
        assert np.all(ds.episode(e)["intervention"] == 1)
    assert (tmp_path / "h.dagger.json").is_file()


def test_standard_dagger_interrupts_and_expert_takes_over_from_that_state(tmp_path):
    from chi0.sim import make_env

    cfg = DaggerCollectConfig(task="transfer_cube", mode="standard", episodes=1, obs="state", seed=5,
                        detector=DetectorConfig(patience=30))
    res = collect(tmp_path / "s", cfg, policy=HoldPolicy(), runner=make_deploy_runner("sync"))
    assert res.reasons == {"no_progress": 1} and res.interventions == 1
    ds = open_dataset(tmp_path / "s")
    ep = ds.episode(0)
    flags = ep["intervention"]
    n_policy = int((flags == 0).sum())
    # tick 1 sets the baseline, then 30 ticks without progress fire the detector
    assert n_policy == 31 and np.all(flags[:n_policy] == 0) and np.all(flags[n_policy:] == 1)
    assert ds.episode_info(0)["interrupt_reason"] == "no_progress" and ds.episode_info(0)["success"]
    # replaying every recorded action from the same start reproduces every recorded state:
    # the expert continued from the exact state the policy left, nothing was reset in between
    env = make_env("transfer_cube", obs="state", seed=5, max_steps=10_000)
    obs, _ = env.reset(seed=5)
    for t, action in enumerate(ep["action"]):
        np.testing.assert_allclose(obs["observation.state"], ep["observation.state"][t], atol=1e-6)
        obs, *_ = env.step(action)


def test_policy_with_wrong_action_dim_is_refused(tmp_path):
    cfg = DaggerCollectConfig(task="transfer_cube", mode="standard", episodes=1, obs="state")
    with pytest.raises(ValueError, match=r"action_dim is 7, task 'transfer_cube' needs 14"):
        collect(tmp_path / "bad", cfg, policy=HoldPolicy(action_dim=7), runner=make_deploy_runner("sync"))
    assert not (tmp_path / "bad").exists()


def test_unknown_failure_state(tmp_path):
    with pytest.raises(KeyError, match="not in the 'transfer_cube' library"):
        collect(tmp_path / "x", DaggerCollectConfig(failure_states=("nope",), obs="state"))


def test_cli_collect_heuristic(tmp_path, capsys):
    from chi0.cli.main import main

    out = tmp_path / "cli"
    code = main(["dagger", "collect", "--mode", "heuristic", "--task", "transfer_cube", "--episodes", "1",
                 "--no-images", "--failure-states", "cube_rotated", "--out", str(out)])
    assert code == 0
    assert "dagger.heuristic: saved=" in capsys.readouterr().out
    result = json.loads((tmp_path / "cli.dagger.json").read_text())
    assert result["episodes_attempted"] == 1 and result["failure_states"] == {"cube_rotated": 1}
    if result["episodes_saved"]:
        assert open_dataset(out).num_episodes == 1
    else:
        assert not out.exists()
    assert main(["dagger", "collect", "--mode", "standard", "--episodes", "1", "--out", str(tmp_path / "x")]) == 1
    assert "--policy" in capsys.readouterr().err


def test_stage_advantage_estimator_drives_the_interruption(tmp_path):
    seen = []

    def advantage(then, now):  # a stand-in estimator: "no progress" once the arm state stops changing
        seen.append(1)
        return float(np.abs(now["observation.state"] - then["observation.state"]).max())

    cfg = DaggerCollectConfig(task="transfer_cube", mode="standard", episodes=1, obs="state", seed=2,
                        detector=DetectorConfig(patience=20, advantage_every=5, min_advance=0.05))
    res = collect(tmp_path / "adv", cfg, policy=HoldPolicy(), runner=make_deploy_runner("sync"),
                  advantage_fn=advantage)
    assert seen and res.reasons == {"no_progress": 1}
    flags = open_dataset(tmp_path / "adv").episode(0)["intervention"]
    assert flags[0] == 0 and flags[-1] == 1


def test_dagger_data_merges_with_sim_demonstrations(tmp_path):
    from chi0.data import merge_datasets, with_constant_columns
    from chi0.sim.collect import CollectConfig as DemoConfig
    from chi0.sim.collect import collect as collect_demos

    demos = tmp_path / "demos"
    collect_demos(demos, DemoConfig(task="transfer_cube", episodes=1, obs="state"))
    collect(tmp_path / "h", DaggerCollectConfig(episodes=1, obs="state", failure_states=("handover_dropped",),
                                          keep_failed=True))
    merged = merge_datasets([with_constant_columns(demos, tmp_path / "demos_i", {"intervention": 1}), tmp_path / "h"], tmp_path / "m")
    ds = open_dataset(merged)
    assert ds.num_episodes == 2 and ds.tasks == open_dataset(demos).tasks  # same prompt, one task
    h = ds.episode(1)
    assert np.all(ds.episode(0)["intervention"] == 1) and np.all(h["intervention"] == 1)
    assert 0.0 <= h["progress_gt"].min() <= h["progress_gt"].max() <= 1.0
