"""Inference in a child process: same chunks as in process, and the robot holds when the child dies."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from chi0.deploy import AsyncRuntime, KinematicRobot, SafetyConfig, SafetyLayer, make_buffer
from chi0.deploy.serve.inference_process import (
    HoldOnLossBuffer,
    InferenceDied,
    ProcessPolicy,
    ProcessPolicyConfig,
)

from .conftest import ACTION_DIM, CHUNK


def _obs(rng: np.random.Generator) -> dict:
    return {"observation.state": rng.standard_normal(ACTION_DIM).astype(np.float32), "task": "fold"}


def test_child_process_returns_the_in_process_chunks(tiny_checkpoint):
    from chi0.policy import load_policy

    rng = np.random.default_rng(0)
    observations = [_obs(rng) for _ in range(3)]
    local = load_policy(tiny_checkpoint, seed=0)
    child = ProcessPolicy(ProcessPolicyConfig(checkpoint=str(tiny_checkpoint), seed=0))
    try:
        assert child.metadata.action_dim == ACTION_DIM and child.metadata.chunk_length == CHUNK
        for obs in observations:
            np.testing.assert_allclose(child.predict_chunk(obs), local.predict_chunk(obs), atol=1e-5)
        assert child.pid != os.getpid()
    finally:
        child.close()


def _running_on_chunks(buffer: HoldOnLossBuffer, ticks: int = 30, timeout_s: float = 60.0) -> None:
    """Wait until the loop has run `ticks` ticks since its first chunk and has pending actions now: a
    fixed delay is not enough on a loaded machine, where the child's first chunks can come late."""
    deadline, first = time.monotonic() + timeout_s, None
    while time.monotonic() < deadline:
        if first is None and len(buffer):
            first = buffer.t
        if first is not None and buffer.t >= first + ticks and len(buffer):
            return
        time.sleep(0.002)


def _run_and_kill(policy: ProcessPolicy, steps: int, kill_at_s: float) -> tuple[list, dict, BaseException | None]:
    robot = KinematicRobot(np.zeros(ACTION_DIM, np.float32), control_rate_hz=50)
    buffer = HoldOnLossBuffer(make_buffer("smoothing"), policy.lost)
    seen: dict = {}

    def killer() -> None:
        _running_on_chunks(buffer)
        seen["kill_tick"] = buffer.t
        os.kill(policy.pid, signal.SIGKILL)
        policy.lost.wait(5)
        seen["tick"] = buffer.t

    timer = threading.Timer(kill_at_s, killer)
    timer.start()
    error = None
    try:
        res = AsyncRuntime(policy, robot, buffer, safety=SafetyLayer(SafetyConfig(max_delta=None)), rate_hz=50,
                           inference_rate_hz=10).run(max_steps=steps)
        out = [res]
    except RuntimeError as exc:
        out, error = [], exc
    timer.join()
    seen["held_for_loss"] = buffer.held_for_loss
    return out, seen, error


def test_robot_holds_within_one_tick_and_inference_restarts(tiny_checkpoint):
    # normal scheduling: this test is about holding and restarting; an idle-class child gets no CPU while
    # other work fills the cores, and then no chunk arrives to hold after
    policy = ProcessPolicy(ProcessPolicyConfig(checkpoint=str(tiny_checkpoint), on_death="restart", sched="normal",
                                               nice=0))
    try:
        out, seen, error = _run_and_kill(policy, steps=600, kill_at_s=2.0)
    finally:
        policy.close()
    assert error is None
    res = out[0]
    t = seen["tick"]
    assert policy.deaths == 1 and policy.restarts == 1
    kill = seen["kill_tick"]
    assert not res.held[kill - 20:kill].all()  # running on chunks before the kill
    assert res.held[t + 1:t + 10].all()  # held from the next tick on
    held_action = res.actions[t + 1]
    np.testing.assert_array_equal(res.actions[t + 1:t + 10], np.repeat(held_action[None], 9, axis=0))
    assert not res.held[-20:].all(), "inference never resumed after the restart"


def test_exit_on_death_stops_the_run_with_the_robot_held(tiny_checkpoint):
    policy = ProcessPolicy(ProcessPolicyConfig(checkpoint=str(tiny_checkpoint), on_death="exit"))
    try:
        out, _, error = _run_and_kill(policy, steps=100000, kill_at_s=1.5)
    finally:
        policy.close()
    assert not out and isinstance(error.__cause__, InferenceDied)
    assert "died" in str(error.__cause__) and "\n" not in str(error.__cause__)
    assert policy.restarts == 0 and policy.lost.is_set()  # held from the moment the death was seen


def test_on_death_flag_is_validated(tiny_checkpoint):
    with pytest.raises(ValueError, match="on_death"):
        ProcessPolicy(ProcessPolicyConfig(checkpoint=str(tiny_checkpoint), on_death="pray"))


def test_chi0_deploy_says_so_in_one_line_and_stops_when_asked(tiny_checkpoint, capsys, monkeypatch, tmp_path):
    import multiprocessing as mp

    from chi0.deploy.jobs import DeployConfig, run_deploy

    act = KinematicRobot.act
    seen = {"moving": 0}

    def act_then_kill(self, action):  # once the policy's chunks drive the robot, kill inference
        act(self, action)
        if np.any(action != 0):
            seen["moving"] += 1
            if seen["moving"] == 10:
                for child in mp.active_children():
                    if child.name == "chi0-inference":
                        os.kill(child.pid, signal.SIGKILL)

    monkeypatch.setattr(KinematicRobot, "act", act_then_kill)
    result = run_deploy(DeployConfig(policy=str(tiny_checkpoint), robot="kinematic:14", steps=1500, rate=50,
                                     on_inference_death="exit", out=str(tmp_path)))
    assert seen["moving"] >= 10
    assert result["inference"] == "child_process" and "died" in result["stopped"]
    assert result["episodes"] == []  # the episode did not run to its end
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("deploy:")]
    assert len(lines) == 1 and "--on-inference-death exit" in lines[0]
