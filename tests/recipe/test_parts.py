"""Composed parts: pooling DAgger evidence over runs."""

from __future__ import annotations

import json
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


@pytest.mark.sim
def test_lockstep_buffer_cells_equal_one_at_a_time() -> None:
    """The recipe's buffers table runs each cell in lockstep on reused robots; its figures must be
    those of one episode at a time on fresh robots (same seeds, same noise, same slips)."""
    pytest.importorskip("chi0.sim")
    import torch

    from chi0.eval.evidence import compare_buffers
    from chi0.policy import FlowMatchingPolicy, PolicyConfig, unit_stats
    from chi0.policy.adapter import FlowPolicyAdapter
    from chi0.recipe.parts import LockstepCells

    stats = unit_stats(14)
    torch.manual_seed(0)
    policy = FlowPolicyAdapter(FlowMatchingPolicy(PolicyConfig(chunk_length=12, num_steps=3), stats=stats), seed=0)
    kwargs = dict(task="transfer_cube", buffers=["sync", "smoothing+rtc"], delays=[3], episodes=5, seed=21,
                  max_steps=40, env_kwargs={"perturbations": {"slip_prob": 0.2, "action_noise": 0.01}})
    alone = compare_buffers(policy, **kwargs)
    cells = LockstepCells(batch=2)  # 5 episodes on 2 robots: robots are reset to later seeds mid-cell
    try:
        together = compare_buffers(policy, run_cell=cells, **kwargs)
    finally:
        cells.close()
    assert len(together["cells"]) == 2
    for a, b in zip(alone["cells"], together["cells"], strict=True):
        assert a["trials"] == b["trials"]
        for key in ("success_rate", "score", "retries", "mean_abs_jerk", "boundary_jump", "steps"):
            assert a[key] == b[key] or (a[key] != a[key] and b[key] != b[key]), key
    assert len({c["mean_abs_jerk"] for c in together["cells"]}) == 2  # the buffers really differ


@pytest.mark.sim
def test_buffer_trials_run_to_the_tasks_own_limit() -> None:
    """The buffers table once cut every trial at 400 ticks (8 s: transfer_cube's limit), so on handover_bin
    (45 s) no buffer could succeed. Unset, the limit is the task's, as in `chi0 eval sim`."""
    pytest.importorskip("chi0.sim")
    import torch

    from chi0.eval.evidence import compare_buffers
    from chi0.policy import FlowMatchingPolicy, PolicyConfig, unit_stats
    from chi0.policy.adapter import FlowPolicyAdapter
    from chi0.sim.tasks import get_task

    torch.manual_seed(0)
    untrained = FlowPolicyAdapter(FlowMatchingPolicy(PolicyConfig(chunk_length=12, num_steps=2), stats=unit_stats(14)),
                                  seed=0)  # never succeeds: every trial runs to the limit
    table = compare_buffers(untrained, task="insertion", buffers=["sync"], delays=[0], episodes=1)
    assert table["max_steps"] == get_task("insertion").max_steps == 500
    assert table["cells"][0]["steps"] == 500


def test_lockstep_cells_refuse_a_policy_that_cannot_batch() -> None:
    from chi0.deploy.episode import EpisodeConfig
    from chi0.recipe.parts import LockstepCells

    class RowByRow:
        def predict_chunk(self, obs, **kw):  # pragma: no cover - never called
            raise AssertionError

    with pytest.raises(TypeError, match="RowByRow: lockstep cells need a policy that batches"):
        LockstepCells()(RowByRow(), EpisodeConfig(), [0], lambda s: None)


def test_a_stopped_buffers_step_redoes_only_the_shards_it_had_not_finished(tmp_path, monkeypatch) -> None:
    """The paper profile's buffers step runs ~an hour; a run stopped in it resumes per shard of trials."""
    from chi0.recipe import pipeline
    from chi0.recipe.config import RecipeConfig

    ran: list[tuple[str, int]] = []

    def fake(policy, *, buffers, seed, episodes, keep_episodes, **kwargs):
        ran.append((buffers[0], seed))
        eps = [{"seed": seed + i, "is_success": True, "score": 1.0, "sim_seconds": 1.0} for i in range(episodes)]
        return {"cells": [{"buffer": buffers[0], "delay": 8, "episode_summaries": eps}]}

    monkeypatch.setattr(pipeline, "compare_buffers", fake)
    monkeypatch.setattr(pipeline, "load_any_policy", lambda ckpt, seed: object())
    cfg = RecipeConfig.quick(workers=1, buffer_trials=5, trial_shard=2)
    base = cfg.seed + 30_000
    prev = {"tda_data": {"policy_tda": "ckpt"}}
    done = pipeline.BUFFERS[0]
    eps = [{"seed": base + i, "is_success": False, "score": 0.0, "sim_seconds": 1.0} for i in range(2)]
    (tmp_path / f"cells_{done}_0+2.json").write_text(json.dumps(  # what a stopped run had finished
        {"cells": [{"buffer": done, "delay": 8, "episode_summaries": eps}]}))
    out = pipeline.step_buffers(cfg)(tmp_path, prev)
    assert ran == [(b, base + lo) for b in pipeline.BUFFERS for lo in (0, 2, 4) if (b, lo) != (done, 0)]
    first = out["cells"][0]
    assert first["buffer"] == done and first["episodes"] == 5
    assert [t["seed"] for t in first["trials"]] == [base + i for i in range(5)]  # the shards joined in seed order
    assert first["success_rate"] == 3 / 5  # the kept shard's two failures and the new shards' three successes
    ran.clear()
    pipeline.step_buffers(cfg)(tmp_path, prev)
    assert ran == []
    # a stopped run with another split (trial_shard is not one of the step's settings): its shards are not
    # joined into this one's, which would count their trials twice
    out = pipeline.step_buffers(cfg.replace(trial_shard=3))(tmp_path, prev)
    assert ran == [(b, base + lo) for b in pipeline.BUFFERS for lo in (0, 3)]
    assert [t["seed"] for t in out["cells"][0]["trials"]] == [base + i for i in range(5)]


@pytest.mark.sim
def test_sharded_buffer_cells_equal_one_unsharded_table(tmp_path, monkeypatch) -> None:
    """Shards of trial seeds joined give the table one `compare_buffers` call over all the seeds gives."""
    pytest.importorskip("chi0.sim")
    import torch

    from chi0.eval.evidence import compare_buffers
    from chi0.policy import FlowMatchingPolicy, PolicyConfig, unit_stats
    from chi0.policy.adapter import FlowPolicyAdapter
    from chi0.recipe import pipeline
    from chi0.recipe.config import RecipeConfig
    from chi0.recipe.parts import LockstepCells

    torch.manual_seed(0)
    policy = FlowPolicyAdapter(FlowMatchingPolicy(PolicyConfig(chunk_length=12, num_steps=2), stats=unit_stats(14)),
                               seed=0)
    monkeypatch.setattr(pipeline, "BUFFERS", ("sync", "smoothing+rtc"))
    monkeypatch.setattr(pipeline, "load_any_policy", lambda ckpt, seed: policy)
    cfg = RecipeConfig.quick(workers=1, buffer_trials=3, trial_shard=2, max_steps=40)
    out = pipeline.step_buffers(cfg)(tmp_path, {"tda_data": {"policy_tda": "ckpt"}})
    cells = LockstepCells()
    try:
        whole = compare_buffers(policy, task=cfg.task, buffers=list(pipeline.BUFFERS), delays=list(cfg.buffer_delays),
                                episodes=3, seed=cfg.seed + 30_000, max_steps=40, run_cell=cells,
                                env_kwargs={"perturbations": cfg.perturbations})
    finally:
        cells.close()
    assert out["cells"] == whole["cells"]
