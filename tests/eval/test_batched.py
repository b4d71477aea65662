"""Batched trials: one policy call per tick for many envs, and the same records as one trial at a time."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from chi0.eval.records import read_records  # noqa: E402
from chi0.eval.sim import SimTrialConfig, run_sim_trials  # noqa: E402
from chi0.policy import FlowMatchingPolicy, PolicyConfig, unit_stats  # noqa: E402
from chi0.policy.adapter import FlowPolicyAdapter  # noqa: E402

DIM = 14


def _stats() -> dict:
    return unit_stats(DIM)


def _adapter(*, advantage: bool = False, cfg_scale: float | None = None, train_rtc: int = 0,
             chunk: int = 50, seed: int = 0) -> FlowPolicyAdapter:
    """An untrained (seeded) flow policy at the default width: its chunks are noisy and state-dependent,
    so any difference in noise or arithmetic shows up in the executed trajectory."""
    torch.manual_seed(seed)
    cfg = PolicyConfig(state_dim=DIM, action_dim=DIM, chunk_length=chunk, advantage_conditioned=advantage,
                       train_rtc_max_delay=train_rtc, num_steps=4)
    model = FlowMatchingPolicy(cfg, stats=_stats())
    return FlowPolicyAdapter(model, seed=seed, cfg_scale=cfg_scale,
                             default_indicator="positive" if advantage else None)


@pytest.mark.parametrize("case", ["plain", "rtc_guidance", "rtc_training", "cfg", "cfg_rtc"])
def test_each_row_of_a_batched_call_equals_a_batch_of_one(case: str) -> None:
    policy = _adapter(advantage=case.startswith("cfg"), cfg_scale=1.7 if case.startswith("cfg") else None,
                      train_rtc=6 if case == "rtc_training" else 0)
    rng = np.random.default_rng(1)
    n = 13
    obs = [{"observation.state": rng.standard_normal(DIM).astype(np.float32), "task": "transfer"} for _ in range(n)]
    rtc = "rtc" in case
    # mixed prefix lengths and delays: rows are grouped, and each group must still be exact
    prefixes = [rng.standard_normal((20 + i % 3, DIM)).astype(np.float32) if rtc else None for i in range(n)]
    delays = [(i % 2) * 4 if rtc else 0 for i in range(n)]
    alone = np.stack([policy.predict_chunks([obs[i]], prefixes=[prefixes[i]], delays=[delays[i]],
                                            generators=[policy.noise_stream(100 + i)])[0] for i in range(n)])
    for size in (2, 5, n):
        batched = np.concatenate([
            policy.predict_chunks(obs[j:j + size], prefixes=prefixes[j:j + size], delays=delays[j:j + size],
                                  generators=[policy.noise_stream(100 + i) for i in range(j, min(j + size, n))])
            for j in range(0, n, size)])
        np.testing.assert_array_equal(batched, alone)  # exactly, not approximately
    # the row noise is the trial's own: another seed gives another chunk
    other = policy.predict_chunks([obs[0]], prefixes=[prefixes[0]], delays=[delays[0]],
                                  generators=[policy.noise_stream(999)])[0]
    assert not np.array_equal(other, alone[0])


def _pixel_adapter() -> FlowPolicyAdapter:
    torch.manual_seed(0)
    cfg = PolicyConfig(state_dim=DIM, action_dim=DIM, chunk_length=12, cameras=["observation.images.top"],
                       image_shape=[3, 48, 64], num_steps=3)
    return FlowPolicyAdapter(FlowMatchingPolicy(cfg, stats=_stats()), seed=0)


def test_a_camera_policy_row_is_the_same_in_any_batch() -> None:
    """oneDNN convolutions differ by batch size at rounding level: images are encoded one at a time."""
    policy = _pixel_adapter()
    rng = np.random.default_rng(0)
    obs = [{"observation.state": rng.standard_normal(DIM).astype(np.float32), "task": "transfer",
            "observation.images.top": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)} for _ in range(9)]
    alone = np.stack([policy.predict_chunks([o], generators=[policy.noise_stream(i)])[0] for i, o in enumerate(obs)])
    batched = policy.predict_chunks(obs, generators=[policy.noise_stream(i) for i in range(9)])
    np.testing.assert_array_equal(batched, alone)


def test_predict_chunk_after_reseed_draws_the_trials_stream() -> None:
    policy = _adapter()
    ob = {"observation.state": np.zeros(DIM, np.float32), "task": "transfer"}
    policy.reseed(7)
    seq = [policy.predict_chunk(ob) for _ in range(3)]
    gen = policy.noise_stream(7)
    for chunk in seq:  # chunk k of trial seed 7 gets the k-th draw of stream 7, in either path
        np.testing.assert_array_equal(policy.predict_chunks([ob], generators=[gen])[0], chunk)


def _records(path: Path) -> list[dict]:
    return [asdict(r) for r in read_records(path)]


SIM = pytest.importorskip("chi0.sim")

# every buffer with latency (RTC prefixes, in-flight chunks), and the blocking and default ones without
CASES = [(b, 3) for b in ("sync", "naive_async", "smoothing", "smoothing+rtc", "rtc", "temporal_ensembling",
                          "aggregate")] + [("sync", 0), ("smoothing", 0)]


@pytest.mark.sim
@pytest.mark.parametrize(("buffer", "latency"), CASES)
def test_batched_and_one_at_a_time_trials_give_the_same_records(tmp_path: Path, buffer: str, latency: int) -> None:
    policy = _adapter(chunk=12)
    cfg = dict(task="transfer_cube", buffer=buffer, latency=latency, trials=5, seed=11, max_steps=30)
    # 5 trials on 2 envs: envs are reset to the next seed mid-run, the pool refills
    run_sim_trials(policy, tmp_path / "batched.jsonl", SimTrialConfig(batch=2, **cfg))
    run_sim_trials(policy, tmp_path / "single.jsonl", SimTrialConfig(batch=1, **cfg))
    batched, single = _records(tmp_path / "batched.jsonl"), _records(tmp_path / "single.jsonl")
    assert [r["seed"] for r in batched] == [11, 12, 13, 14, 15]
    assert batched == single
    # the trials did differ from one another (noise and start states are per trial)
    assert len({r["extra"]["mean_abs_jerk"] for r in batched}) > 1


@pytest.mark.sim
def test_perturbed_long_horizon_trials_are_the_same_batched(tmp_path: Path) -> None:
    """Slips and action noise draw from each env's own per-episode stream: lockstep must not mix them."""
    policy = _adapter(chunk=12)
    cfg = dict(task="handover_bin", buffer="smoothing", latency=4, trials=4, seed=2, max_steps=40,
               perturbations={"slip_prob": 0.2, "action_noise": 0.05})
    run_sim_trials(policy, tmp_path / "b.jsonl", SimTrialConfig(batch=3, **cfg))
    run_sim_trials(policy, tmp_path / "s.jsonl", SimTrialConfig(batch=1, **cfg))
    assert _records(tmp_path / "b.jsonl") == _records(tmp_path / "s.jsonl")


@pytest.mark.sim
def test_pixel_trials_are_the_same_batched(tmp_path: Path) -> None:
    policy = _pixel_adapter()
    cfg = dict(task="transfer_cube", buffer="smoothing", latency=2, trials=3, seed=4, max_steps=15)
    run_sim_trials(policy, tmp_path / "b.jsonl", SimTrialConfig(batch=3, **cfg))
    run_sim_trials(policy, tmp_path / "s.jsonl", SimTrialConfig(batch=1, **cfg))
    batched = _records(tmp_path / "b.jsonl")
    assert batched[0]["extra"]["obs"] == "pixels"
    assert batched == _records(tmp_path / "s.jsonl")


@pytest.mark.sim
def test_cfg_and_rtc_guided_trials_are_the_same_batched(tmp_path: Path) -> None:
    policy = _adapter(advantage=True, cfg_scale=1.5, chunk=12)
    cfg = dict(task="transfer_cube", buffer="smoothing+rtc", latency=4, trials=4, seed=3, max_steps=30)
    run_sim_trials(policy, tmp_path / "b.jsonl", SimTrialConfig(batch=4, **cfg))
    run_sim_trials(policy, tmp_path / "s.jsonl", SimTrialConfig(batch=1, **cfg))
    assert _records(tmp_path / "b.jsonl") == _records(tmp_path / "s.jsonl")


class CountingPolicy:
    """Wraps an adapter and counts batched calls and their sizes."""

    def __init__(self, inner: FlowPolicyAdapter) -> None:
        self.inner = inner
        self.metadata = inner.metadata
        self.sizes: list[int] = []

    def reseed(self, seed: int) -> None:
        self.inner.reseed(seed)

    def noise_stream(self, seed: int):
        return self.inner.noise_stream(seed)

    def predict_chunk(self, observation, **kw):
        self.sizes.append(1)
        return self.inner.predict_chunk(observation, **kw)

    def predict_chunks(self, observations, **kw):
        self.sizes.append(len(observations))
        return self.inner.predict_chunks(observations, **kw)


@pytest.mark.sim
def test_one_policy_call_per_request_tick(tmp_path: Path) -> None:
    policy = CountingPolicy(_adapter(chunk=12))
    cfg = SimTrialConfig(task="transfer_cube", buffer="smoothing", latency=0, trials=4, seed=0, max_steps=20, batch=4)
    run_sim_trials(policy, tmp_path / "r.jsonl", cfg)
    # smoothing asks at every tick: 20 ticks, each one call with all four envs
    assert policy.sizes == [4] * 20
    assert all(r.extra["requests"] == 20 for r in read_records(tmp_path / "r.jsonl"))


def test_batch_zero_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="batch"):
        run_sim_trials("unused", tmp_path / "r.jsonl", SimTrialConfig(batch=0))


@pytest.mark.sim
def test_cli_batched_default_and_one_at_a_time_flag_agree(tmp_path: Path) -> None:
    from chi0.cli.main import main
    from chi0.policy import save_checkpoint

    save_checkpoint(_adapter(chunk=10).model, tmp_path / "ckpt")
    common = ["eval", "sim", "--policy", str(tmp_path / "ckpt"), "--buffer", "smoothing", "--latency", "2",
              "--trials", "3", "--max-steps", "20", "--seed", "5"]
    assert main([*common, "--batch", "2", "--out", str(tmp_path / "b.jsonl")]) == 0
    assert main([*common, "--one-at-a-time", "--out", str(tmp_path / "s.jsonl")]) == 0
    assert json.loads((tmp_path / "b.result.json").read_text())["config"]["batch"] == 2
    assert json.loads((tmp_path / "s.result.json").read_text())["config"]["batch"] == 1
    assert _records(tmp_path / "b.jsonl") == _records(tmp_path / "s.jsonl")


# environments stepped in worker processes: without delay (stepped after the policy call) and with it
# (stepped while the policy computes, RTC prefixes), pixels, perturbations; 5 trials on 3 envs in
# 2 workers (resets mid-run)
WORKER_CASES = [("transfer_cube", "smoothing", 0, None), ("transfer_cube", "smoothing+rtc", 3, None),
                ("handover_bin", "smoothing", 4, {"slip_prob": 0.2, "action_noise": 0.05})]


@pytest.mark.sim
@pytest.mark.parametrize(("task", "buffer", "latency", "perturbations"), WORKER_CASES)
def test_envs_in_worker_processes_give_the_same_records(tmp_path: Path, task: str, buffer: str, latency: int,
                                                        perturbations: dict | None) -> None:
    policy = _adapter(chunk=12)
    cfg = dict(task=task, buffer=buffer, latency=latency, trials=5, seed=21, max_steps=30,
               perturbations=perturbations)
    run_sim_trials(policy, tmp_path / "w.jsonl", SimTrialConfig(batch=3, env_workers=2, **cfg))
    run_sim_trials(policy, tmp_path / "s.jsonl", SimTrialConfig(batch=1, **cfg))
    workers = _records(tmp_path / "w.jsonl")
    assert [r["seed"] for r in workers] == [21, 22, 23, 24, 25]
    assert workers == _records(tmp_path / "s.jsonl")


@pytest.mark.sim
def test_pixel_envs_in_worker_processes_give_the_same_records(tmp_path: Path) -> None:
    policy = _pixel_adapter()
    cfg = dict(task="transfer_cube", buffer="smoothing", latency=2, trials=3, seed=4, max_steps=15)
    run_sim_trials(policy, tmp_path / "w.jsonl", SimTrialConfig(batch=3, env_workers=2, **cfg))
    run_sim_trials(policy, tmp_path / "s.jsonl", SimTrialConfig(batch=1, **cfg))
    assert _records(tmp_path / "w.jsonl") == _records(tmp_path / "s.jsonl")


def test_env_worker_choice(monkeypatch) -> None:
    from chi0.eval.env_workers import auto_env_workers

    monkeypatch.delenv("CHI0_TASK_WORKER", raising=False)
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    monkeypatch.setattr("os.getloadavg", lambda: (0.1, 0.1, 0.1))  # an idle 2-core machine
    assert auto_env_workers(32) == 2
    assert auto_env_workers(32, delay=0) == 2
    assert auto_env_workers(4) == 1  # with a delay one worker overlaps the simulator with the policy
    assert auto_env_workers(4, delay=0) == 0  # without one, a single worker only adds round trips
    assert auto_env_workers(32, env_steps=5_000) == 0  # too short to earn back the workers' start
    assert auto_env_workers(32, video=True) == 0  # the camera renders in this process
    monkeypatch.setattr("os.getloadavg", lambda: (1.6, 1.6, 1.6))  # this process and 0.6 of others
    assert auto_env_workers(32) == 1
    monkeypatch.setattr("os.getloadavg", lambda: (3.2, 3.2, 3.2))
    assert auto_env_workers(32) == 0  # no core free of other work
    monkeypatch.setattr("os.getloadavg", lambda: (0.1, 0.1, 0.1))
    monkeypatch.setattr("os.cpu_count", lambda: 1)
    assert auto_env_workers(32) == 0
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    monkeypatch.setenv("CHI0_TASK_WORKER", "1")  # inside a backend task: the shards fill the cores
    assert auto_env_workers(32) == 0


@pytest.mark.sim
def test_consecutive_runs_reuse_their_env_workers(tmp_path: Path) -> None:
    from chi0.eval import env_workers

    policy = _adapter(chunk=12)
    cfg = SimTrialConfig(task="transfer_cube", buffer="smoothing", latency=2, trials=4, seed=8, max_steps=20,
                         batch=4, env_workers=2)
    run_sim_trials(policy, tmp_path / "a.jsonl", cfg)
    hosts = env_workers._shared["hosts"]
    run_sim_trials(policy, tmp_path / "b.jsonl", cfg)
    assert env_workers._shared["hosts"] is hosts and hosts.alive()
    assert _records(tmp_path / "a.jsonl") == _records(tmp_path / "b.jsonl")
    env_workers.close_shared_hosts()
    assert not hosts.alive()


def test_negative_env_workers_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="env_workers"):
        run_sim_trials("unused", tmp_path / "r.jsonl", SimTrialConfig(env_workers=-1))
