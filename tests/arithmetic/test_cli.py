"""`chi0 merge` end to end on real chi0 FlowMatchingPolicy checkpoints and LeRobot fixtures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from chi0.arithmetic.api import MergeConfig, run_merge
from chi0.arithmetic.validation import build_problem
from chi0.cli.main import main


@pytest.fixture
def policy_candidates(tmp_path, lerobot_fixtures) -> tuple[list[Path], Path]:
    from chi0.data import open_dataset
    from chi0.policy import FlowMatchingPolicy, PolicyConfig, save_checkpoint

    val = lerobot_fixtures / "v30_state_only"
    stats = open_dataset(val).stats
    cfg = PolicyConfig(state_dim=7, action_dim=7, chunk_length=5, dim=16, depth=1, heads=2)
    paths = []
    for i in range(3):
        torch.manual_seed(i)
        st = {k: {s: np.asarray(v, dtype=np.float32) + (0.5 * i if s == "mean" else 0.0) for s, v in d.items()}
              for k, d in stats.items()}
        model = FlowMatchingPolicy(cfg, stats=st)
        paths.append(save_checkpoint(model, tmp_path / f"cand{i}"))
    return paths, val


def test_merge_cli_every_strategy(policy_candidates, tmp_path, capsys):
    cands, val = policy_candidates
    out = tmp_path / "merged"
    code = main(["merge", "--candidates", *map(str, cands), "--val", str(val), "--strategy", "all",
                 "--out", str(out), "--batch-size", "8", "--num-batches", "2", "--iterations", "3"])
    assert code == 0
    report = json.loads((out / "merge_report.json").read_text())
    assert (out / "merge_report.png").stat().st_size > 1000
    names = [s["strategy"] for s in report["strategies"]]
    assert names == ["average", "inverse_loss", "gradient_descent", "adaptive_gradient_descent", "greedy",
                     "greedy_soup"]
    losses = [c["loss"] for c in report["candidates"]]
    assert all(isinstance(v, float) for v in losses) and len(set(losses)) == 3
    for s in report["strategies"]:
        assert abs(sum(s["alpha"]) - 1) < 1e-9 and s["merged_loss"] is not None
        assert (out / s["strategy"] / "model.safetensors").is_file()
        assert (out / s["strategy"] / "stats.safetensors").is_file()
    assert report["baselines"]["single_best"]["loss"] == min(losses)
    greedy = next(s for s in report["strategies"] if s["strategy"] == "greedy")
    assert greedy["merged_loss"] <= min(losses)  # greedy starts from the best single candidate
    assert "merge:" in capsys.readouterr().out

    # The reported merged loss is the loss of the checkpoint on disk, stats included.
    from chi0.policy import load_checkpoint

    merged = load_checkpoint(out / "inverse_loss")
    assert merged.config.chunk_length == 5
    problem = build_problem([out / "inverse_loss"], val=val, batch_size=8, num_batches=2)
    inv = next(s for s in report["strategies"] if s["strategy"] == "inverse_loss")
    assert problem.candidate_losses()[0] == pytest.approx(inv["merged_loss"], rel=1e-6)


def test_reported_loss_is_the_loss_of_the_written_merge_for_either_accumulation(policy_candidates, tmp_path):
    cands, val = policy_candidates
    for acc in ("float32", "float64"):
        out = tmp_path / f"m_{acc}"
        report = run_merge(cands, out, MergeConfig(strategies=["inverse_loss"], accumulate=acc, batch_size=8,
                                                   num_batches=2), val=val)
        on_disk = build_problem([out], val=val, batch_size=8, num_batches=2).candidate_losses()[0]
        assert report["strategies"][0]["merged_loss"] == on_disk  # exactly: the same weights, bit for bit


def test_stats_are_mixed_and_change_the_loss(policy_candidates):
    cands, val = policy_candidates
    problem = build_problem(cands[:2], val=val, batch_size=8, num_batches=1)
    stats_key = "@stats/action/mean"
    assert not torch.equal(problem.states[0][stats_key], problem.states[1][stats_key])
    mixed = problem.mix([0.5, 0.5])
    torch.testing.assert_close(mixed[stats_key], (problem.states[0][stats_key] + problem.states[1][stats_key]) / 2)
    # same weights, other candidate's stats: a different loss
    swapped = dict(problem.states[0])
    swapped[stats_key] = problem.states[1][stats_key]
    assert problem.evaluator.loss(swapped) != problem.candidate_losses()[0]


def test_single_strategy_writes_checkpoint_in_out(lerobot_fixtures, tmp_path):
    out = tmp_path / "avg"
    report = run_merge([lerobot_fixtures / "act_tiny", lerobot_fixtures / "act_tiny_b"], out,
                       MergeConfig(strategies=["average"]))
    assert (out / "model.safetensors").is_file() and (out / "merge_report.json").is_file()
    assert report["strategies"][0]["alpha"] == [0.5, 0.5] and report["validation"] is None
    assert report["candidates"][0]["format"] == "lerobot"


def test_cli_accumulate_and_workers_reach_the_merge(lerobot_fixtures, tmp_path):
    out = tmp_path / "f32"
    code = main(["merge", "--candidates", str(lerobot_fixtures / "act_tiny"), str(lerobot_fixtures / "act_tiny_b"),
                 "--out", str(out), "--accumulate", "float32", "--workers", "1"])
    assert code == 0
    merge = json.loads((out / "merge_report.json").read_text())["strategies"][0]["merge"]
    assert merge["accumulate"] == "float32" and merge["workers"] == 1


def test_cli_errors_are_one_line(lerobot_fixtures, tmp_path, capsys):
    code = main(["merge", "--candidates", str(lerobot_fixtures / "act_tiny"), str(lerobot_fixtures / "act_tiny_b"),
                 "--strategy", "greedy", "--out", str(tmp_path / "x")])
    assert code == 1
    err = capsys.readouterr().err
    assert "need validation data" in err and not (tmp_path / "x").exists()
    code = main(["merge", "--candidates", str(lerobot_fixtures / "act_tiny"), str(lerobot_fixtures / "act_tiny_b"),
                 "--strategy", "greedy", "--val", str(lerobot_fixtures / "v30_state_only"),
                 "--out", str(tmp_path / "y")])
    assert code == 1 and "--loss MODULE:FUNCTION" in capsys.readouterr().err
