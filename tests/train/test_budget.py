"""How long `fit` trains: epochs when no step count is given, a time budget, and what the result file says."""

from __future__ import annotations

import argparse
import logging

import pytest

from chi0.cli.args import seconds
from chi0.policy import FlowMatchingPolicy, PolicyConfig
from chi0.policy.synthetic import SyntheticChunkDataset
from chi0.train import TrainConfig, fit, lr_lambda
from chi0.train.fit import planned_steps
from chi0.utils import read_json
from chi0.utils.cores import free_cores, usable_cores

H, E = 8, 4


def _policy(ds) -> FlowMatchingPolicy:
    return FlowMatchingPolicy(PolicyConfig(state_dim=14, action_dim=14, env_state_dim=E, chunk_length=H, dim=32,
                                           depth=1), ds.stats())


def test_without_steps_the_run_is_sized_from_epochs(tmp_path, caplog):
    ds = SyntheticChunkDataset(40, chunk_length=H, env_dim=E)
    cfg = TrainConfig(epochs=2.5, batch_size=8, log_every=5, val_every=10**6, plot=False)
    assert planned_steps(cfg, 40, 8) == 13  # ceil(2.5 * 40 / 8)
    with caplog.at_level(logging.INFO, logger="chi0.train.fit"):
        result = fit(_policy(ds), ds, config=cfg, out_dir=tmp_path)
    assert result.steps == 13
    assert "13 steps at batch 8 = 2.60 epochs of 40 items (epochs=2.5)" in caplog.text
    res = read_json(tmp_path / "train_result.json")
    assert res["planned_steps"] == 13 and res["stop_reason"] == "steps" and res["epochs"] == pytest.approx(2.6)


def test_a_budget_under_one_pass_is_warned_about_with_its_epochs(tmp_path, caplog):
    ds = SyntheticChunkDataset(64, chunk_length=H, env_dim=E)
    with caplog.at_level(logging.WARNING, logger="chi0.train.fit"):
        fit(_policy(ds), ds, config=TrainConfig(steps=2, batch_size=8, plot=False, val_every=10**6), out_dir=tmp_path)
    assert "less than one pass" in caplog.text and "0.25 epochs" in caplog.text


def test_a_time_budget_stops_the_run_and_the_result_says_where(tmp_path):
    ds = SyntheticChunkDataset(32, chunk_length=H, env_dim=E)
    cfg = TrainConfig(epochs=10**6, batch_size=8, max_time_s=0.6, log_every=1, plot=False, val_every=10**6)
    result = fit(_policy(ds), ds, config=cfg, out_dir=tmp_path)
    res = read_json(tmp_path / "train_result.json")
    assert result.stopped_early and res["stop_reason"] == "max_time_s" and res["steps"] == result.steps
    assert 0 < result.steps < res["planned_steps"]


def test_the_schedule_follows_the_time_budget_when_it_runs_ahead_of_the_steps():
    at = {f: lr_lambda(50, warmup=10, total=1000, min_ratio=0.05, time_frac=f) for f in (0.0, 0.5, 1.0)}
    assert at[0.0] > 0.99 and at[0.5] == pytest.approx(0.525, abs=1e-3) and at[1.0] == pytest.approx(0.05)
    assert lr_lambda(990, warmup=10, total=1000, min_ratio=0.05, time_frac=0.1) < 0.06  # the steps lead


def test_durations_parse_with_units_and_refuse_nonsense():
    assert (seconds("90"), seconds("90s"), seconds("20m"), seconds("1.5h")) == (90.0, 90.0, 1200.0, 5400.0)
    for bad in ("", "m", "-5m", "soon"):
        with pytest.raises(argparse.ArgumentTypeError):
            seconds(bad)


def test_free_cores_is_between_one_and_the_usable_cores():
    assert 1 <= free_cores(0.05) <= usable_cores()
