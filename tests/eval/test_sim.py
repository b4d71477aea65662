"""`run_sim_trials`: records from real simulated trials (when the sim and deploy parts exist)."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest

from chi0.eval.records import read_records
from chi0.eval.report import report_from_files
from chi0.eval.sim import SimTrialConfig, run_sim_trials
from chi0.policy.protocol import PolicyMetadata


def test_bad_config_is_rejected_before_running(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="trials"):
        run_sim_trials("unused", tmp_path / "r.jsonl", SimTrialConfig(trials=0))
    with pytest.raises(ValueError, match="latency"):
        run_sim_trials("unused", tmp_path / "r.jsonl", SimTrialConfig(latency=-1))


class HoldPolicy:
    """A real (if useless) policy: every chunk repeats the current joint state, so the arms hold still."""

    def __init__(self, chunk_length: int = 10) -> None:
        self._meta = PolicyMetadata(action_dim=14, chunk_length=chunk_length, control_rate_hz=50.0, state_dim=14)
        self.calls = 0

    @property
    def metadata(self) -> PolicyMetadata:
        return self._meta

    def predict_chunk(self, observation, *, prefix=None, delay=0, indicator=None) -> np.ndarray:
        self.calls += 1
        state = np.asarray(observation["observation.state"], dtype=np.float32)
        return np.repeat(state[None], self._meta.chunk_length, axis=0)


def _sim_part(name: str, fallback_module: str):
    """`chi0.sim.<name>` (the contract), else its defining submodule while the package has no __init__."""
    try:
        sim = importlib.import_module("chi0.sim")
        importlib.import_module("chi0.deploy.runtime")
        if hasattr(sim, name):
            return getattr(sim, name)
        return getattr(importlib.import_module(fallback_module), name)
    except (ImportError, AttributeError):
        return None


make_env = _sim_part("make_env", "chi0.sim.tasks")
make_expert = _sim_part("make_expert", "chi0.sim.tasks")
needs_sim = pytest.mark.skipif(make_env is None or make_expert is None,
                               reason="chi0.sim make_env/make_expert or chi0.deploy runtime not available")


class ExpertPolicy:
    """The benchmark's scripted expert behind the `Policy` protocol: one-action chunks, closed loop."""

    def __init__(self, env) -> None:
        self.env = env
        self.expert = make_expert(env)
        self.metadata = PolicyMetadata(action_dim=14, chunk_length=1, control_rate_hz=50.0, state_dim=14)

    def predict_chunk(self, observation, *, prefix=None, delay=0, indicator=None) -> np.ndarray:
        if getattr(self.env, "step_count", 1) == 0:  # a new trial: forget the previous plan
            self.expert.reset()
        return np.asarray(self.expert.act(), dtype=np.float32)[None]


@pytest.mark.sim
@needs_sim
def test_sim_trials_of_a_still_policy_fail_and_keep_their_settings(tmp_path: Path) -> None:
    out = tmp_path / "trials.jsonl"
    policy = HoldPolicy()
    env = make_env("transfer_cube", max_steps=40)
    cfg = SimTrialConfig(task="transfer_cube", buffer="smoothing", latency=4, trials=2, seed=3, max_steps=40)
    result = run_sim_trials(policy, out, cfg, env=env)
    records = read_records(out)
    assert len(records) == 2 and policy.calls > 0
    assert [r.seed for r in records] == [3, 4]
    assert all(r.variant == "smoothing-d4" and r.task == "transfer_cube" for r in records)
    assert all(not r.success for r in records)  # holding still never transfers the cube
    for r in records:
        assert r.duration_s == pytest.approx(r.extra["steps"] / 50.0)
        assert 0 < r.extra["steps"] <= 40 and r.extra["latency"] == 4
    assert result["summary"].startswith("eval sim: task=transfer_cube, variant=smoothing-d4, trials=2")
    assert Path(result["result"]).is_file()
    rep = report_from_files([out], tmp_path / "rep", plots=False)
    assert rep["groups"][0]["success_rate"]["mean"] == 0.0


@pytest.mark.sim
@needs_sim
def test_sim_trials_of_the_expert_succeed_and_score_like_the_simulator(tmp_path: Path) -> None:
    out = tmp_path / "trials.jsonl"
    env = make_env("transfer_cube")
    run_sim_trials(ExpertPolicy(env), out, SimTrialConfig(buffer="sync", latency=0, trials=2, seed=0), env=env)
    records = read_records(out)
    assert sum(r.success for r in records) >= 1  # the expert succeeds >= 95 % from default starts
    rep = report_from_files([out], tmp_path / "rep", plots=False)
    group = rep["groups"][0]
    assert group["score_source"] == "rubric:transfer_cube"
    # The report scores milestones with the shipped rubric; it must agree with the simulator's own score.
    assert group["average_score"]["mean"] == pytest.approx(sum(r.score for r in records) / len(records))
    assert group["throughput"]["mean"] == pytest.approx(
        3600 * sum(r.success for r in records) / sum(r.duration_s for r in records))


def _contract_sim() -> bool:
    try:
        return hasattr(importlib.import_module("chi0.sim"), "make_env")
    except ImportError:
        return False


@pytest.mark.sim
@pytest.mark.skipif(not _contract_sim(), reason="chi0.sim.make_env not exported yet")
def test_cli_runs_trials_of_a_saved_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    torch = pytest.importorskip("torch")
    from chi0.cli.main import main
    from chi0.policy import FlowMatchingPolicy, PolicyConfig, save_checkpoint

    torch.manual_seed(0)
    save_checkpoint(FlowMatchingPolicy(PolicyConfig(chunk_length=10, dim=32, depth=1, heads=2, num_steps=2)),
                    tmp_path / "ckpt")
    out = tmp_path / "trials.jsonl"
    code = main(["eval", "sim", "--policy", str(tmp_path / "ckpt"), "--task", "transfer_cube", "--buffer",
                 "smoothing", "--latency", "8", "--trials", "2", "--max-steps", "30", "--out", str(out)])
    assert code == 0
    assert "eval sim: task=transfer_cube, variant=smoothing-d8, trials=2" in capsys.readouterr().out
    records = read_records(out)
    assert len(records) == 2 and all(r.extra["policy"] == str(tmp_path / "ckpt") for r in records)
