"""The runtime: safety layer, simulated-time loop (delays, RTC prefix, server loss) and the wall-clock loop."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from chi0.deploy import (
    AsyncRuntime,
    EpisodeConfig,
    KinematicRobot,
    LatencyEstimator,
    SafetyConfig,
    SafetyLayer,
    make_buffer,
    run_simulated,
    smoothness,
)
from chi0.deploy.serve.client import WebsocketPolicy
from chi0.deploy.serve.server import PolicyServer, ServerConfig
from chi0.policy.scripted import ReplayPolicy, TrajectoryPolicy


def test_safety_rejects_nonfinite_chunks_and_limits_actions():
    s = SafetyLayer(SafetyConfig(lower=[-1, -1], upper=[1, 1], max_delta=0.25, action_dim=2))
    assert s.check_chunk(np.array([[0.0, np.nan]])) is None
    assert s.check_chunk(np.array([[0.0, np.inf]])) is None
    assert s.check_chunk(np.zeros((3, 5))) is None  # wrong action dim
    assert s.check_chunk(np.zeros((3, 2))) is not None
    assert s.chunks_rejected == 3
    assert s.filter(None) is None  # nothing to hold yet
    np.testing.assert_allclose(s.filter(np.array([5.0, 0.1], np.float32)), [1.0, 0.1])  # joint limit
    np.testing.assert_allclose(s.filter(np.array([-1.0, 0.1], np.float32)), [0.75, 0.1])  # max change per tick
    np.testing.assert_allclose(s.filter(np.array([np.nan, 0.0], np.float32)), [0.75, 0.1])  # held
    np.testing.assert_allclose(s.filter(None), [0.75, 0.1])
    assert s.actions_clipped == 2 and s.actions_held == 1


def test_latency_estimator_median_to_ticks():
    est = LatencyEstimator(window=3)
    assert est.delay_steps(0.02) == 0
    for x in (0.5, 0.05, 0.07, 0.09):  # the 0.5 outlier falls out of the window
        est.add(x)
    assert est.median_s == pytest.approx(0.07)
    assert est.delay_steps(0.02) == 4  # ceil(0.07 / 0.02)
    assert est.delay_steps(0.035) == 2


def _sine(T=400, A=3):
    t = np.arange(T, dtype=np.float32)[:, None]
    return (0.5 * np.sin(t / 20 + np.arange(A))).astype(np.float32)


@pytest.mark.parametrize("delay", [0, 4, 8])
def test_simulated_delay_is_deterministic_and_aligned(delay):
    traj = _sine()
    runs = []
    for _ in range(2):
        robot = KinematicRobot(traj[0])
        res = run_simulated(TrajectoryPolicy(traj, 20), robot, make_buffer("naive_async"),
                            config=EpisodeConfig(delay=delay, max_steps=120), safety=SafetyLayer(SafetyConfig(max_delta=None)))
        runs.append(res)
    np.testing.assert_array_equal(runs[0].actions, runs[1].actions)
    res = runs[0]
    # the first chunk lands `delay` ticks late: those ticks hold the start state
    assert res.held[:delay].all() and not res.held[delay:].any()
    # naive switching drops exactly the stale head, so an exact policy is followed exactly afterwards
    np.testing.assert_allclose(res.actions[delay:], traj[delay:120], atol=1e-6)
    assert res.requests >= 120 // 20 and res.failures == 0


def test_smoothing_reduces_boundary_jumps_of_inconsistent_chunks():
    traj = _sine()
    jumps = {}
    for name in ("naive_async", "smoothing"):
        policy = TrajectoryPolicy(traj, 50, chunk_noise=0.05, seed=1)
        res = run_simulated(policy, KinematicRobot(traj[0]), make_buffer(name),
                            config=EpisodeConfig(delay=8, max_steps=300), safety=SafetyLayer(SafetyConfig(max_delta=None)))
        jumps[name] = smoothness(res.actions, res.boundaries, 0.02)["boundary_jump"]
    assert jumps["smoothing"] < 0.5 * jumps["naive_async"], jumps


def test_sync_waits_during_inference():
    traj = _sine()
    res = run_simulated(TrajectoryPolicy(traj, 10), KinematicRobot(traj[0]), make_buffer("sync"),
                        config=EpisodeConfig(delay=5, max_steps=60), safety=SafetyLayer(SafetyConfig(max_delta=None)))
    # pattern: 5 held ticks, 10 executed, repeated
    assert res.held.tolist() == ([True] * 5 + [False] * 10) * 4


def test_rtc_buffers_send_pending_prefix_and_delay():
    chunks = np.cumsum(np.ones((6, 10, 2), np.float32), axis=1)
    policy = ReplayPolicy(chunks)
    run_simulated(policy, KinematicRobot(np.zeros(2)), make_buffer("smoothing+rtc"),
                  config=EpisodeConfig(delay=3, max_steps=30))
    assert policy.calls[0]["prefix"] is None and policy.calls[0]["delay"] == 3  # nothing pending yet
    later = [c for c in policy.calls[1:] if c["prefix"] is not None]
    assert later and all(c["delay"] == 3 for c in later)


def test_nan_chunk_is_dropped_and_last_safe_action_held():
    good = np.full((5, 2), 0.3, np.float32)
    bad = good.copy()
    bad[2, 1] = np.nan
    policy = ReplayPolicy(np.stack([good] + [bad] * 20))
    res = run_simulated(policy, KinematicRobot(np.zeros(2)), make_buffer("naive_async"),
                        config=EpisodeConfig(delay=0, max_steps=12))
    assert np.isfinite(res.actions).all()
    assert res.safety["chunks_rejected"] >= 1
    np.testing.assert_allclose(res.actions[5:], 0.3)  # ran out the good chunk, then held its last action
    assert res.held[5:].all()


def test_server_loss_holds_then_recovers_in_simulated_time():
    chunk = np.tile(np.linspace(0.0, 0.2, 10, dtype=np.float32)[:, None], (1, 14))
    server = PolicyServer(ReplayPolicy(chunk[None]), ServerConfig(port=0)).start()
    port = server.port
    state = {"server": server}

    def on_tick(t: int) -> None:
        if t == 12:
            state["server"].stop()  # the server dies mid-run
        if t == 40:
            state["server"] = PolicyServer(ReplayPolicy(chunk[None] + 1.0), ServerConfig(port=port)).start()

    client = WebsocketPolicy(f"ws://127.0.0.1:{port}", timeout_s=5)
    try:
        res = run_simulated(client, KinematicRobot(np.zeros(14)), make_buffer("smoothing"),
                            config=EpisodeConfig(delay=2, max_steps=70, retry_after=4), on_tick=on_tick,
                            safety=SafetyLayer(SafetyConfig(max_delta=0.05)))
    finally:
        client.close()
        state["server"].stop()
    assert res.failures >= 3  # requests during the outage failed, and were retried
    outage = res.held[12:40]
    assert outage.any() and not outage[:2].all()  # ran out the buffer first, then held
    # nothing new while the server was down: the held action never moves
    held_idx = np.nonzero(res.held[12:40])[0] + 12
    assert np.ptp(res.actions[held_idx], axis=0).max() == 0.0
    # recovered: the new server's actions (around 1.0..1.2) are executed, approached at max_delta per tick
    assert not res.held[-10:].any() and res.actions[-1].min() > 0.9
    assert np.abs(np.diff(res.actions, axis=0)).max() <= 0.05 + 1e-6


def test_wall_clock_loop_ticks_at_rate_with_concurrent_inference():
    traj = _sine(2000, 14)
    robot = KinematicRobot(traj[0], control_rate_hz=100)
    rt = AsyncRuntime(TrajectoryPolicy(traj, 50), robot, make_buffer("smoothing"),
                      safety=SafetyLayer(SafetyConfig(max_delta=None)))
    res = rt.run(max_steps=60)
    assert res.steps == 60 and res.requests >= 2 and res.chunks_integrated >= 2
    assert np.isfinite(res.actions).all()
    # absolute deadlines: tick n never comes before start + n·period (a loaded machine can only make it late)
    elapsed = res.tick_times - res.tick_times[0]
    assert np.all(elapsed >= np.arange(60) * 0.01 - 2e-4)  # tick 0 is stamped a few µs after its deadline
    assert res.summary()["rate_hz"] <= 100.5


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling policies")
def test_realtime_priority_is_the_control_threads_only():
    """SCHED_FIFO for the control thread only: an inference thread that inherited it would starve the
    machine (and every thread it starts, e.g. torch's pool, would keep it after the run)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pytest.skip("no permission to switch to SCHED_FIFO here")

    class Recording(TrajectoryPolicy):
        def predict_chunk(self, observation, **kw):
            seen.add(os.sched_getscheduler(0))
            return super().predict_chunk(observation, **kw)

    seen: set[int] = set()
    traj = _sine(400, 14)
    rt = AsyncRuntime(Recording(traj, 50), KinematicRobot(traj[0], control_rate_hz=100), make_buffer("smoothing"),
                      safety=SafetyLayer(SafetyConfig(max_delta=None)), realtime_priority=1)
    control = []
    act = rt.robot.act
    rt.robot.act = lambda a: (control.append(os.sched_getscheduler(0)), act(a))[1]
    rt.run(max_steps=30)
    assert seen == {os.SCHED_OTHER}
    assert set(control) == {os.SCHED_FIFO}
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # restored after the run


def test_compare_buffers_table(tmp_path):
    from chi0.eval.evidence import compare_buffers, format_table
    from chi0.utils import read_json

    traj = _sine(300, 4)
    result = compare_buffers(TrajectoryPolicy(traj, 30, chunk_noise=0.05), buffers=["naive_async", "smoothing"],
                             delays=[0, 4], episodes=2, max_steps=100, max_delta=None,
                             robot_factory=lambda s: KinematicRobot(traj[0]), out=tmp_path)
    cells = {(c["buffer"], c["delay"]): c for c in result["cells"]}
    assert set(cells) == {("naive_async", 0), ("naive_async", 4), ("smoothing", 0), ("smoothing", 4)}
    assert cells[("smoothing", 4)]["boundary_jump"] < cells[("naive_async", 4)]["boundary_jump"]
    assert cells[("naive_async", 4)]["held_ticks"] == 4 and cells[("naive_async", 0)]["held_ticks"] == 0
    assert read_json(tmp_path / "deploy_compare.json")["cells"][0]["episodes"] == 2
    assert "smoothing" in format_table(result)


def test_wall_clock_server_loss_holds_then_resumes():
    import threading

    chunk = np.zeros((1, 20, 14), np.float32)
    server = PolicyServer(ReplayPolicy(chunk), ServerConfig(port=0)).start()
    port = server.port
    state = {"server": server}

    def outage() -> None:
        time.sleep(0.3)
        state["server"].stop()
        time.sleep(0.5)
        state["server"] = PolicyServer(ReplayPolicy(chunk + 0.01), ServerConfig(port=port)).start()

    client = WebsocketPolicy(f"ws://127.0.0.1:{port}", timeout_s=2)
    rt = AsyncRuntime(client, KinematicRobot(np.zeros(14), control_rate_hz=100), make_buffer("naive_async"),
                      retry_s=0.05)
    killer = threading.Thread(target=outage)
    killer.start()
    try:
        res = rt.run(max_steps=200)  # 2 s at 100 Hz
    finally:
        killer.join()
        client.close()
        state["server"].stop()
    assert res.failures >= 1 and res.held.any()  # lost the server: ran dry and held
    assert np.allclose(res.actions[-1], 0.01)  # the restarted server's chunks are executing again
