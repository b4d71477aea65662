"""Early ends: a trial that can no longer succeed stops with its reason, and never one that would succeed.

Each reason is made to fire on a constructed scene (a cube pushed off the table, the towel slid off it,
a policy that holds still); the no-progress rule is checked offline on trials run with early ends off
(their per-step progress), and the same trials with early ends on are the same records wherever the
trial succeeded.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import mujoco
import numpy as np
import pytest

from chi0.deploy.episode import EpisodeConfig, ProgressWatch, run_episode
from chi0.eval.records import TrialRecord, read_records
from chi0.eval.report import report_from_files
from chi0.eval.sim import NO_PROGRESS_S, SimTrialConfig, run_sim_trials, would_cut_successes
from chi0.policy.protocol import PolicyMetadata
from chi0.sim import SimRobot, make_env, make_expert
from chi0.sim.operators import Operator

pytestmark = pytest.mark.sim


class HoldPolicy:
    """Every chunk repeats the current joint state: the arms hold still, nothing ever progresses."""

    metadata = PolicyMetadata(action_dim=14, chunk_length=10, control_rate_hz=50.0, state_dim=14)

    def predict_chunk(self, observation, *, prefix=None, delay=0, indicator=None) -> np.ndarray:
        state = np.asarray(observation["observation.state"], dtype=np.float32)
        return np.repeat(state[None], 10, axis=0)


class OperatorPolicy:
    """The scripted expert degraded by an operator profile (pauses, tremor, missed grasps, drops),
    closed loop with one-action chunks: slow, and it succeeds some trials and fails others."""

    metadata = PolicyMetadata(action_dim=14, chunk_length=1, control_rate_hz=50.0, state_dim=14)

    def __init__(self, env, profile: str) -> None:
        self.env, self.profile, self.actor = env, profile, None

    def predict_chunk(self, observation, *, prefix=None, delay=0, indicator=None) -> np.ndarray:
        if self.env.step_count == 0 or self.actor is None:  # a new trial: its own operator draws
            self.actor = Operator(make_expert(self.env), self.profile, seed=self.env.episode_seed)
        return np.asarray(self.actor.act(), dtype=np.float32)[None]


def _robot(task: str, **env_kwargs) -> SimRobot:
    robot = SimRobot(task, env=make_env(task, **env_kwargs), seed=0)
    robot.reset(seed=0)
    return robot


def _push_off_table(robot: SimRobot) -> None:
    """The cube lifted and put beside the table (x = 0.8 m, the table ends at 0.61): it falls."""
    env = robot.env
    ob = env.objects["box"]
    env.data.qpos[ob.qpos:ob.qpos + 3] = [0.8, 0.5, 0.03]
    mujoco.mj_forward(env.model, env.data)


def _slide_towel_off(robot: SimRobot) -> None:
    """The whole towel put beside its contact box (x 0.63..0.87 m, the box ends at 0.45): it falls."""
    env = robot.env
    env.towel.place(env.data, np.array([0.75, 0.0]), 0.0)
    mujoco.mj_forward(env.model, env.data)


@pytest.mark.parametrize(("task", "scene", "reason"), [("transfer_cube", _push_off_table, "object_off_table"),
                                                       ("handover_bin", _push_off_table, "object_off_table"),
                                                       ("towel_fold", _slide_towel_off, "towel_on_floor")])
def test_a_lost_object_ends_the_trial_with_its_reason(task: str, scene, reason: str) -> None:
    robot = _robot(task, max_steps=200)
    assert robot.info["hopeless"] is None  # a fresh scene can still succeed
    scene(robot)
    result = run_episode(HoldPolicy(), robot, EpisodeConfig(buffer="sync", max_steps=200, early_end=True))
    assert result.end_reason == reason and result.would_end == (reason, result.steps)
    assert result.steps < 20  # 10 cm of free fall: a few ticks, not the 200-tick limit
    assert result.summary()["end_reason"] == reason

    # early ends off: the trial runs to its limit, and says where the rule would have ended it
    robot = _robot(task, max_steps=200)
    scene(robot)
    off = run_episode(HoldPolicy(), robot, EpisodeConfig(buffer="sync", max_steps=200))
    assert off.end_reason == "time_limit" and off.steps == 200
    assert off.would_end == (reason, result.steps)
    np.testing.assert_array_equal(off.actions[:result.steps], result.actions)  # the same trial until then


@pytest.mark.parametrize("early_end", [True, False])
def test_a_diverged_simulation_ends_the_trial_as_unstable(early_end: bool) -> None:
    """MuJoCo answers NaN/Inf/huge values by resetting the state to the model's defaults; the trial must not go
    on from there as if it were the same episode (early ends on or off): it stops, unscored, and says why."""
    robot = _robot("transfer_cube", max_steps=200)
    for _ in range(5):
        robot.env.step(robot.env.current_action())
    score, milestones = robot.env.tracker.score, list(robot.env.tracker.reached)
    robot.env.data.qvel[0] = np.inf  # a blow-up, as a stiff contact or the cloth can produce
    result = run_episode(HoldPolicy(), robot, EpisodeConfig(buffer="sync", max_steps=200, early_end=early_end))
    assert result.end_reason == "simulation_unstable" and result.steps == 1 and not result.info["is_success"]
    assert robot.info["hopeless"] == "simulation_unstable" and not robot.info["is_success"]
    assert robot.env.tracker.score == score and list(robot.env.tracker.reached) == milestones  # the reset is not scored
    robot.reset(seed=1)  # the next episode starts clean
    assert robot.info["hopeless"] is None and not robot.env.diverged


def test_a_policy_that_holds_still_ends_for_no_progress(tmp_path: Path) -> None:
    out = tmp_path / "hold.jsonl"
    cfg = SimTrialConfig(task="transfer_cube", buffer="sync", trials=2, max_steps=300, no_progress_s=1.0, batch=1)
    result = run_sim_trials(HoldPolicy(), out, cfg)
    records = read_records(out)
    assert [r.end_reason for r in records] == ["no_progress", "no_progress"]
    assert all(r.duration_s == pytest.approx(1.0) and r.extra["longest_stall_s"] == pytest.approx(1.0)
               for r in records)
    saved = json.loads(Path(result["result"]).read_text())
    assert saved["early_end"] is True and saved["config"]["early_end"] is True and saved["no_progress_s"] == 1.0
    assert saved["end_reasons"] == {"no_progress": 2} and saved["would_cut_successes"] == []

    # --no-early-end (the CLI's flag is this field): the same trials run to the limit, the rule is noted
    off = run_sim_trials(HoldPolicy(), tmp_path / "off.jsonl", replace(cfg, early_end=False))
    late = read_records(tmp_path / "off.jsonl")
    assert [r.end_reason for r in late] == ["time_limit", "time_limit"]
    assert all(r.duration_s == pytest.approx(6.0) and r.extra["would_end"] == {"reason": "no_progress", "at_s": 1.0}
               for r in late)
    assert off["early_end"] is False and off["end_reasons"] == {"time_limit": 2}

    # the report says how each variant's trials ended
    rep = report_from_files([out], tmp_path / "rep", plots=False)
    assert rep["groups"][0]["end_reasons"] == {"no_progress": 2}
    assert "How the trials ended: sync-d0: 2 no_progress" in (tmp_path / "rep" / "report.md").read_text()


def test_progress_is_any_rise_of_score_milestones_or_stage() -> None:
    watch = ProgressWatch({"score": 0, "milestones": [], "stage": 0}, no_progress_steps=3)
    seen = [watch.update(info, t) for t, info in enumerate([
        {"score": 0, "milestones": [], "stage": 0},  # 1: stall 1
        {"score": 0, "milestones": [], "stage": 1},  # 2: stage up
        {"score": 0, "milestones": [], "stage": 0},  # 3: a drop (stage down) is no progress
        {"score": 0, "milestones": [], "stage": 1},  # 4: regained: progress (a retry is not a stall)
        {"score": 20, "milestones": ["grasp"], "stage": 1},  # 5
        {"score": 20, "milestones": ["grasp"], "stage": 1},  # 6
        {"score": 20, "milestones": ["grasp"], "stage": 1},  # 7
        {"score": 20, "milestones": ["grasp"], "stage": 1},  # 8: stall 3 -> no_progress
    ], start=1)]
    assert watch.progress_steps == [2, 4, 5]
    assert seen == [None] * 7 + ["no_progress"] and watch.would_end == ("no_progress", 8)
    assert watch.longest_stall == 3
    # a robot that reports no progress (a real arm) is never stalled; its own hopeless reason still counts
    arm = ProgressWatch({}, no_progress_steps=1)
    assert [arm.update({}, 1), arm.update({"hopeless": "e_stop"}, 2)] == [None, "e_stop"]
    assert not arm.tracks


def test_end_reason_is_a_record_field() -> None:
    rec = TrialRecord(task="t", variant="v", success=False, duration_s=1.0, end_reason="object_off_table")
    assert json.loads(rec.to_json())["end_reason"] == "object_off_table"
    assert TrialRecord.from_dict(json.loads(rec.to_json())) == rec
    assert "end_reason" not in json.loads(replace(rec, end_reason=None).to_json())  # old records stay as they were
    with pytest.raises(ValueError, match="end_reason"):
        TrialRecord(task="t", variant="v", success=False, duration_s=1.0, end_reason="")
    with pytest.raises(ValueError, match="no_progress_s"):
        SimTrialConfig(no_progress_s=-1.0)
    with pytest.raises(ValueError, match="no_progress_steps"):
        EpisodeConfig(no_progress_steps=0)


def test_the_no_progress_default_is_the_task_familys() -> None:
    """25 s, but towel_fold's own 45 s (its first two-corner grasp can take a slow operator 28 s)."""
    assert SimTrialConfig(task="transfer_cube").no_progress_limit_s == NO_PROGRESS_S == 25.0
    assert SimTrialConfig(task="towel_fold_mirrored").no_progress_limit_s == 45.0
    assert SimTrialConfig(task="towel_fold", no_progress_s=10).no_progress_limit_s == 10.0
    assert SimTrialConfig(task="towel_fold", no_progress_s=0).no_progress_limit_s is None
    assert SimTrialConfig(task="towel_fold").episode(2750).no_progress_steps == 45 * 50
    assert SimTrialConfig(task="towel_fold", no_progress_s=0).episode(2750).no_progress_steps is None


@pytest.mark.slow
def test_the_early_end_cuts_no_trial_that_would_have_succeeded(tmp_path: Path) -> None:
    """'worse' operators (slow, pausing, missing grasps, dropping) on transfer_cube with a 30 s limit,
    longer than the no-progress rule: some succeed, some fail. With early ends off every trial's
    per-step progress is recorded; offline, the default rule would cut none of the successes; with
    early ends on the successes are the same records and actions, and the failures end no later."""
    env = make_env("transfer_cube", max_steps=1500)
    base = SimTrialConfig(task="transfer_cube", buffer="sync", trials=6, seed=0, max_steps=1500, early_end=False)
    runs: dict[bool, dict[int, object]] = {False: {}, True: {}}
    for early in (False, True):
        run_sim_trials(OperatorPolicy(env, "worse"), tmp_path / f"{early}.jsonl", replace(base, early_end=early),
                       env=env, on_trial=lambda i, res, early=early: runs[early].__setitem__(i, res))
    off, on = read_records(tmp_path / "False.jsonl"), read_records(tmp_path / "True.jsonl")
    successes = [r for r in off if r.success]
    assert 0 < len(successes) < len(off)  # the set decides something: successes and failures
    for i, rec in enumerate(off):  # the record's stall is the longest gap of the per-step progress
        progress, last, longest = set(runs[False][i].progress_steps), 0, 0
        for t in range(1, int(rec.extra["steps"]) + 1):
            last = t if t in progress else last
            longest = max(longest, t - last)
        assert rec.extra["longest_stall_s"] == pytest.approx(longest / 50)
    assert would_cut_successes(off, NO_PROGRESS_S) == []
    assert max(r.extra["longest_stall_s"] for r in successes) < NO_PROGRESS_S
    assert any(r.extra["longest_stall_s"] >= NO_PROGRESS_S for r in off if not r.success)  # the rule has work
    for i, (a, b) in enumerate(zip(off, on)):
        if a.success:  # same actions, same outcome, same record
            assert asdict(a) == asdict(b) and b.end_reason == "success"
            np.testing.assert_array_equal(runs[False][i].actions, runs[True][i].actions)
        else:
            assert not b.success and b.duration_s <= a.duration_s
            if b.end_reason != "time_limit":  # ended early: where the rule said it would, with early ends off
                assert a.extra["would_end"] == {"reason": b.end_reason, "at_s": pytest.approx(b.duration_s)}


def test_cli_no_early_end_flag_is_recorded(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from chi0.cli.main import main
    from chi0.policy import FlowMatchingPolicy, PolicyConfig, save_checkpoint, unit_stats

    torch.manual_seed(0)
    save_checkpoint(FlowMatchingPolicy(PolicyConfig(state_dim=14, action_dim=14, chunk_length=10, num_steps=2),
                                       stats=unit_stats(14)), tmp_path / "ckpt")
    common = ["eval", "sim", "--policy", str(tmp_path / "ckpt"), "--trials", "1", "--max-steps", "30",
              "--no-progress-s", "0.2"]
    assert main([*common, "--no-early-end", "--out", str(tmp_path / "off.jsonl")]) == 0
    assert main([*common, "--out", str(tmp_path / "on.jsonl")]) == 0
    off = json.loads((tmp_path / "off.result.json").read_text())
    on = json.loads((tmp_path / "on.result.json").read_text())
    assert off["early_end"] is False and off["config"]["early_end"] is False and off["no_progress_s"] == 0.2
    assert on["early_end"] is True and on["config"]["no_progress_s"] == 0.2
    late, early = read_records(tmp_path / "off.jsonl")[0], read_records(tmp_path / "on.jsonl")[0]
    assert late.extra["steps"] == 30 and late.end_reason == "time_limit"
    # 0.2 s is too short to reach the cube: the rule fires at 10 ticks, and with early ends on it ends there
    assert late.extra["would_end"] == {"reason": "no_progress", "at_s": pytest.approx(0.2)}
    assert early.end_reason == "no_progress" and early.duration_s == pytest.approx(0.2)
