"""Composed parts: pooling DAgger evidence over runs."""

from __future__ import annotations

from pathlib import Path

import pytest

from chi0.eval.records import TrialRecord, append_records
from chi0.eval.summary import summarise_records
from chi0.recipe.parts import pool_evidence_runs


def _records(path: Path, successes: list[bool], duration: float = 10.0) -> str:
    append_records(path, [TrialRecord("transfer_cube", "v", s, duration, 0 if s else 2, [], score=100.0 if s else 40.0)
                          for s in successes])
    return str(path)


def test_pooling_sums_the_trials_of_every_run(tmp_path):
    runs = []
    for i, (demos, heur) in enumerate([([True, False, False, False], [True, True, False, False]),
                                       ([True, True, False, False], [True, True, True, True])]):
        arms = {}
        for arm, succ, frames in (("demos", demos, 100), ("heuristic", heur, 130 + 10 * i)):
            rec = _records(tmp_path / f"r{i}_{arm}.jsonl", succ)
            arms[arm] = {"frames": frames, "dataset": "x", "transfer_cube": summarise_records(rec)}
        runs.append({"task": "transfer_cube", "perturbations": {"slip_prob": 0.02}, "demo_episodes": 5,
                     "demo_frames": 100, "heuristic_added_frames": 30 + 10 * i, "arms": arms})
    pooled = pool_evidence_runs(runs)
    assert pooled["runs"] == 2 and pooled["heuristic_added_frames"] == 35
    demos, heur = pooled["arms"]["demos"], pooled["arms"]["heuristic"]
    assert demos["transfer_cube"]["trials"] == 8 and heur["transfer_cube"]["trials"] == 8
    assert demos["transfer_cube"]["success_rate"]["mean"] == pytest.approx(100 * 3 / 8)
    assert heur["transfer_cube"]["success_rate"]["mean"] == pytest.approx(100 * 6 / 8)
    assert heur["frames"] == 135 and heur["frames_per_run"] == [130, 140]
    assert heur["transfer_cube"]["retry_cost"]["mean"] == pytest.approx(2 * 2 / 8)
