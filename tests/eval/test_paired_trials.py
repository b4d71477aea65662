"""Paired trials: trial i of every variant starts from the same state and meets the same perturbations,
and a stochastic policy's noise in trial i depends on that trial's seed alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gym_aloha")

from tests.deploy.conftest import tiny_checkpoint  # noqa: F401  (fixture)

from chi0.eval.records import read_records
from chi0.eval.sim import SimTrialConfig, run_sim_trials
from chi0.sim import make_env

PERTURB = {"slip_prob": 0.2, "push_prob": 0.2, "action_noise": 0.01}


def _rollout(actions: str, seed: int, steps: int = 40) -> tuple[np.ndarray, list[np.ndarray], dict]:
    env = make_env("transfer_cube", obs="state", perturbations=PERTURB)
    try:
        obs, _ = env.reset(seed=seed)
        start = np.concatenate([obs["observation.state"], obs["observation.environment_state"]])
        rng = np.random.default_rng(99)
        noise = []
        for _ in range(steps):
            a = env.current_action().astype(np.float64)
            if actions == "move":
                a[:6] += rng.normal(0, 0.05, 6)
                a[7:13] += rng.normal(0, 0.05, 6)
            a = np.clip(a, env.action_space.low + 0.05, env.action_space.high - 0.05)
            env.step(a)
            applied = env.data.ctrl[env.arms["left"].ctrl[:6]]
            noise.append(applied - a[:6])
        return start, noise, env._perturb_rng.bit_generator.state
    finally:
        env.close()


def test_same_seed_same_start_and_perturbation_draws_whatever_the_policy_does() -> None:
    start_hold, noise_hold, state_hold = _rollout("hold", seed=7)
    start_move, noise_move, state_move = _rollout("move", seed=7)
    np.testing.assert_array_equal(start_hold, start_move)
    np.testing.assert_allclose(noise_hold, noise_move, atol=1e-12)  # action noise of step t is shared
    assert state_hold == state_move  # every slip/push draw consumed identically
    _, noise_other, _ = _rollout("hold", seed=8)
    assert not np.allclose(noise_hold, noise_other)  # and it is a function of the seed


def test_a_trial_depends_on_its_seed_only(tmp_path: Path, tiny_checkpoint: Path) -> None:  # noqa: F811
    cfg = dict(task="transfer_cube", buffer="smoothing", latency=2, perturbations={"slip_prob": 0.05},
               max_steps=40, request_every=5)
    run_sim_trials(tiny_checkpoint, tmp_path / "all.jsonl", SimTrialConfig(trials=3, seed=10, **cfg))
    run_sim_trials(tiny_checkpoint, tmp_path / "tail.jsonl", SimTrialConfig(trials=1, seed=12, **cfg))
    every = read_records(tmp_path / "all.jsonl")
    tail = read_records(tmp_path / "tail.jsonl")
    assert [r.seed for r in every] == [10, 11, 12]

    def facts(r):
        return (r.seed, r.success, r.duration_s, r.retries, r.score, r.extra.get("mean_abs_jerk"))

    assert facts(every[2]) == facts(tail[0])
    assert facts(every[0]) != facts(every[2])  # different seeds do differ
