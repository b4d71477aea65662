"""The Piper driver against a fake Piper firmware on python-can's virtual bus (no hardware).

The firmware answers with frames laid out by piper_sdk's own protocol code and integrates the
commanded joints with a first-order lag, so these tests exercise the SDK's real decode path.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from chi0.deploy.robots.piper import (
    PIPER_GRIPPER_STROKE_UM,
    PIPER_JOINT_LIMITS_RAD,
    PiperConfig,
    PiperRobot,
    parse_piper_spec,
    piper_sdk_available,
)

pytestmark = [
    pytest.mark.skipif(not piper_sdk_available(), reason="piper_sdk / python-can not installed (pip install 'chi0[piper]')"),
    pytest.mark.filterwarnings("ignore:The 'bustype' argument is deprecated:DeprecationWarning"),  # inside piper_sdk
]

from .piper_helpers import TowardTarget, fake_rig, rig_config  # noqa: E402


def _robot(arms: dict[str, str], **kw) -> PiperRobot:
    return PiperRobot(rig_config(arms, **kw))


def test_connect_enables_and_converts_units():
    start = [10_000, 45_000, -60_000, 5_000, -20_000, 90_000]  # 0.001 degrees
    with fake_rig(initial_joints_mdeg=start) as (fws, arms):
        fws[0].gripper = fws[0].gripper_target = 35_000  # µm: half the stroke
        with _robot(arms) as robot:
            assert all(fw.enabled for fw in fws)
            assert [e.kind for e in fws[0].events][:2] == ["enable", "mode"]
            assert fws[0].ctrl_mode == 0x01  # CAN command mode, confirmed by the status frame
            state = robot.observe()["observation.state"]
            assert state.shape == (14,)
            np.testing.assert_allclose(state[:6], np.deg2rad(np.array(start) / 1000), atol=1e-5)
            assert state[6] == pytest.approx(35_000 / PIPER_GRIPPER_STROKE_UM, abs=1e-3)
            np.testing.assert_allclose(state[7:13], state[:6], atol=1e-5)  # same start on the right arm
        time.sleep(0.05)
        assert all(fw.events[-1].kind == "disable" and not fw.enabled for fw in fws)
        assert all([e.kind for e in fw.events][-2:] == ["estop", "disable"] for fw in fws)  # damped, then off


def test_runtime_50hz_for_2s_with_smoothing_tracks_through_the_lag():
    from chi0.deploy import AsyncRuntime, make_buffer
    from chi0.deploy.episode import robot_safety

    with fake_rig() as (fws, arms), _robot(arms) as robot:
        start = robot.reset()["observation.state"]
        target = start.copy()
        target[[0, 7]] = [0.4, -0.4]
        target[[6, 13]] = [0.8, 0.2]
        policy = TowardTarget(target, chunk_length=20)
        res = AsyncRuntime(policy, robot, make_buffer("smoothing"), safety=robot_safety(robot, 14, 0.05),
                           rate_hz=50, inference_rate_hz=10).run(max_steps=100)
        s = res.summary()
        assert s["steps"] == 100 and policy.calls >= 10 and s["chunks_integrated"] >= 10
        # never faster than asked (no bunching); slower only by ticks a loaded test machine skipped
        assert s["rate_hz"] < 55
        time.sleep(0.3)  # let the first-order lag settle
        final = robot.observe()["observation.state"]
        np.testing.assert_allclose(final[[0, 7]], [0.4, -0.4], atol=0.02)
        np.testing.assert_allclose(final[[6, 13]], [0.8, 0.2], atol=0.02)
        assert fws[0].commands >= 3 * 90  # three joint frames per tick reached the firmware


def test_commands_are_clamped_to_documented_limits_and_nan_never_sent():
    with fake_rig(n_arms=1) as (fws, arms), _robot(arms) as robot:
        robot.reset()
        wild = np.array([5.0, -1.0, 1.0, 9.0, -9.0, 7.0, 3.0], np.float32)
        for _ in range(120):  # the driver's velocity limit (3 rad/s here) ramps to the limits
            robot.act(wild)
            time.sleep(0.01)
        fw = fws[0]
        hi = np.array([lim[1] for lim in PIPER_JOINT_LIMITS_RAD])
        lo = np.array([lim[0] for lim in PIPER_JOINT_LIMITS_RAD])
        lim_mdeg_hi, lim_mdeg_lo = np.rad2deg(hi) * 1000, np.rad2deg(lo) * 1000
        assert np.all(fw.max_target_mdeg <= lim_mdeg_hi + 1) and np.all(fw.min_target_mdeg >= lim_mdeg_lo - 1)
        np.testing.assert_allclose(fw.targets, np.clip(np.rad2deg(wild[:6]) * 1000, lim_mdeg_lo, lim_mdeg_hi),
                                   atol=1)
        assert fw.gripper_target == PIPER_GRIPPER_STROKE_UM
        assert robot.info["clamped"] >= 100
        before = fw.targets.copy()
        robot.act(np.full(7, np.nan, np.float32))  # NaN: the last command is repeated instead
        time.sleep(0.03)
        assert np.isfinite(fw.targets).all()
        np.testing.assert_allclose(fw.targets, before)


def test_feedback_lost_mid_run_holds_last_command_and_reports(caplog):
    with fake_rig(n_arms=1) as (fws, arms), _robot(arms, stale_after_s=0.1, max_hold_s=5.0) as robot:
        robot.reset()
        first = np.array([0.3, 0.6, -0.6, 0.0, 0.0, 0.0, 0.5], np.float32)
        for _ in range(20):
            robot.act(first)
            time.sleep(0.01)
        fws[0].mute()
        time.sleep(0.2)
        seen = robot.observe()
        assert seen["feedback_stale"]
        moved = first.copy()
        moved[0] = -0.5
        before = robot.stale_ticks
        with caplog.at_level("WARNING"):
            for _ in range(10):
                robot.act(moved)
                time.sleep(0.01)
        assert robot.info["feedback_stale"] and robot.stale_ticks - before == 10
        assert sum("feedback stale" in r.message for r in caplog.records) == 1  # reported once
        # held: the firmware's target is still the last command sent with fresh feedback
        assert fws[0].targets[0] == pytest.approx(math.degrees(0.3) * 1000, abs=1)
        # not extrapolated: the state is the last one seen while feedback was fresh
        np.testing.assert_array_equal(robot.observe()["observation.state"], seen["observation.state"])
        fws[0].mute(False)
        time.sleep(0.05)
        robot.act(moved)
        time.sleep(0.03)
        assert not robot.info["feedback_stale"]
        # recovery ramps from the last command sent: one tick moves at most max speed × 2 periods
        step = math.degrees(0.3) * 1000 - fws[0].targets[0]
        assert 0 < step <= math.degrees(3.0 * 2 / 50) * 1000 + 1
        for _ in range(60):
            robot.act(moved)
            time.sleep(0.01)
        assert fws[0].targets[0] == pytest.approx(math.degrees(-0.5) * 1000, abs=1)


def test_no_enable_answer_fails_within_the_timeout():
    with fake_rig(n_arms=1, answer_enable=False) as (_, arms):
        robot = _robot(arms, enable_timeout_s=0.5)
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match=arms["left"]) as err:
            robot.reset()
        assert time.monotonic() - t0 < 2.0
        assert "\n" not in str(err.value)


def test_nonexistent_can_channel_is_one_line_naming_it():
    robot = PiperRobot(parse_piper_spec("left=nocan_zz9"))
    with pytest.raises(ValueError, match="nocan_zz9") as err:
        robot.reset()
    assert "\n" not in str(err.value)


def test_cli_nonexistent_channel_and_dim_mismatch_refused_before_motion(tiny_checkpoint):
    env = dict(os.environ, CHI0_NO_PROGRESS="1", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "chi0", "deploy", "--policy", str(tiny_checkpoint),
                        "--inference", "thread", "--robot", "piper:left=nocan_zz8,right=nocan_zz7", "--steps", "5"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "nocan_zz8" in lines[0], r.stderr

    from chi0.deploy.jobs import DeployConfig, run_deploy

    with fake_rig(n_arms=1) as (fws, arms):  # a 14-d policy on a one-arm (7-d) robot
        with pytest.raises(ValueError, match="action_dim 14"):
            run_deploy(DeployConfig(policy=str(tiny_checkpoint), robot=f"piper:left={arms['left']},interface=virtual",
                                    inference="thread", steps=5))
        time.sleep(0.05)
        assert fws[0].events == [] and fws[0].commands == 0


def test_sigint_mid_run_parks_damps_and_disables(tmp_path: Path):
    script = tmp_path / "run.py"
    report = tmp_path / "report.json"
    script.write_text(textwrap.dedent(f"""
        import json, signal, sys, time
        # a test run started in the background by a non-interactive shell inherits SIGINT ignored;
        # Python then installs no KeyboardInterrupt handler, so restore it as a terminal would have it
        signal.signal(signal.SIGINT, signal.default_int_handler)
        import numpy as np
        sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
        from piper_helpers import RAISED_MDEG, TowardTarget, fake_rig, rig_config
        from chi0.deploy import AsyncRuntime, make_buffer
        from chi0.deploy.robots.piper import PiperRobot
        with fake_rig(initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
            robot = PiperRobot(rig_config(arms))
            try:
                with robot:
                    start = robot.reset()["observation.state"]
                    print("running", flush=True)
                    AsyncRuntime(TowardTarget(start + 0.1), robot, make_buffer("smoothing"), rate_hz=50,
                                 inference_rate_hz=10).run(
                        max_steps=100000)
            except KeyboardInterrupt:
                time.sleep(0.1)
                json.dump({{"events": [[e.kind for e in fw.events] for fw in fws],
                           "enabled": [fw.enabled for fw in fws], "commands": [fw.commands for fw in fws],
                           "heights": [fw.disable_heights for fw in fws], "fell": [fw.fell_rad for fw in fws]}},
                          open({str(report)!r}, "w"))
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.stdout.readline().strip() == "running"
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 0
    out = json.loads(report.read_text())
    assert out["enabled"] == [False, False]
    assert all(ev[-2:] == ["estop", "disable"] for ev in out["events"]) and min(out["commands"]) > 0
    assert all(h[-1] < 0.05 for h in out["heights"]) and max(out["fell"]) < 0.05  # parked: nothing dropped


def test_spec_parsing():
    cfg = parse_piper_spec("right=can1,left=can0,interface=virtual,rate=100")
    assert list(cfg.arms.items()) == [("left", "can0"), ("right", "can1")]
    assert cfg.interface == "virtual" and cfg.control_rate_hz == 100
    assert cfg.speed_percent == 30 and PiperConfig().speed_percent == 30  # piper_ros's, not 100
    cfg = parse_piper_spec("left=can0,speed=40,hold=0.2,rest=0:0.1:-0.1:0:0:0")
    assert cfg.speed_percent == 40 and cfg.max_hold_s == 0.2 and cfg.rest_pose == (0, 0.1, -0.1, 0, 0, 0)
    with pytest.raises(ValueError, match="bogus"):
        parse_piper_spec("left=can0,bogus=1")
    with pytest.raises(ValueError, match="speed"):
        parse_piper_spec("left=can0,speed=150")
    with pytest.raises(ValueError, match="rest"):
        parse_piper_spec("left=can0,rest=0:0")


def test_nan_policy_through_the_runtime_never_reaches_the_arm():
    from chi0.deploy import AsyncRuntime, make_buffer
    from chi0.deploy.episode import robot_safety

    class NaNPolicy(TowardTarget):
        def predict_chunk(self, observation, **kw):
            chunk = super().predict_chunk(observation, **kw)
            chunk[3:, 2] = np.nan
            return chunk

    with fake_rig(n_arms=1) as (fws, arms), _robot(arms) as robot:
        start = robot.reset()["observation.state"]
        policy = NaNPolicy(start + 0.2, chunk_length=10)
        res = AsyncRuntime(policy, robot, make_buffer("smoothing"), safety=robot_safety(robot, 7, 0.05),
                           rate_hz=50, inference_rate_hz=10).run(max_steps=30)
        time.sleep(0.03)
        assert res.summary()["chunks_rejected"] >= 1 and policy.calls >= 1
        assert np.isfinite(fws[0].targets).all() and np.isfinite(fws[0].max_target_mdeg).all()
        np.testing.assert_allclose(fws[0].targets, np.rad2deg(start[:6]) * 1000, atol=1)  # held where it was


def test_chi0_deploy_on_the_rig_with_child_process_inference(tiny_checkpoint, tmp_path):
    from chi0.deploy.jobs import DeployConfig, run_deploy

    with fake_rig() as (fws, arms):
        spec = f"piper:left={arms['left']},right={arms['right']},interface=virtual,stale=0.3,hold=5,bus=5"
        result = run_deploy(DeployConfig(policy=str(tiny_checkpoint), robot=spec, steps=100, rate=50,
                                         prompt="fold the towel", max_delta=0.01, out=str(tmp_path)))
        time.sleep(0.05)
    ep = result["episodes"][0]
    assert result["inference"] == "child_process" and result["stopped"] is None
    assert ep["steps"] == 100 and ep["chunks_integrated"] >= 1 and "stale_ticks" in ep and "clamped" in ep
    assert all(fw.commands >= 3 * 100 for fw in fws)  # every tick reached both arms
    assert all([e.kind for e in fw.events][-2:] == ["estop", "disable"] for fw in fws)
    assert (tmp_path / "deploy_result.json").is_file()
    stop = json.loads((tmp_path / "deploy_result.json").read_text())["robot_stop"]
    assert all(stop[arm] == {"parked": True, "damped": True, "disabled": True} for arm in ("left", "right"))
