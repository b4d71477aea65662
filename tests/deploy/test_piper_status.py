"""The Piper driver reads the arm's status every tick and stops the run on what it finds.

Faults are injected into the fake firmware's status and driver frames (laid out by piper_sdk's
own protocol code), the bus is muted or the adapter unplugged, a camera frozen: each must end the run with its
reason, hold meanwhile, and still end parked or damped — never a silent hold to the end.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from chi0.deploy.robots.piper import PiperFault, PiperRobot, piper_dry_run, piper_sdk_available

pytestmark = [
    pytest.mark.skipif(not piper_sdk_available(), reason="piper_sdk / python-can not installed (pip install 'chi0[piper]')"),
    pytest.mark.filterwarnings("ignore:The 'bustype' argument is deprecated:DeprecationWarning"),  # inside piper_sdk
]

from .piper_helpers import RAISED_MDEG, TowardTarget, fake_rig, rig_config, unplug_adapter  # noqa: E402


def _run_until_done(robot: PiperRobot, target: np.ndarray, seconds: float = 3.0) -> int:
    ticks = 0
    deadline = time.monotonic() + seconds
    while not robot.done and time.monotonic() < deadline:
        robot.act(target)
        ticks += 1
        time.sleep(0.02)
    return ticks


FAULTS = {
    "teach": (lambda fw: fw.press_teach(), "teach mode"),
    "estop": (lambda fw: fw.press_estop(), "EMERGENCY_STOP"),
    "collision": (lambda fw: fw.inject(arm_status=0x07, foc_bits={3: 0x10}), "j3 collision"),
    "err_code": (lambda fw: fw.inject(err_code=1 << (8 + 2)), "j3 angle limit exceeded"),
    "driver_error": (lambda fw: fw.inject(foc_bits={2: 0x20}), "j2 driver error"),
    "left_can_mode": (lambda fw: setattr(fw, "ctrl_mode", 0x00), "left CAN control"),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_status_fault_stops_the_run_with_its_reason_and_holds(fault):
    inject, reason = FAULTS[fault]
    with fake_rig(n_arms=1, initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        fw = fws[0]
        robot = PiperRobot(rig_config(arms))
        try:
            start = robot.reset()["observation.state"]
            target = start.copy()
            target[0] += 0.3
            _run_until_done(robot, target, 0.3)
            assert not robot.done
            inject(fw)
            time.sleep(0.05)
            modes_before = fw.mode_frames
            _run_until_done(robot, target + 0.2)
            assert robot.done and reason in robot.fault and reason in robot.info["stopped"], robot.fault
            held = fw.targets.copy()
            for _ in range(5):
                robot.act(target + 0.4)  # after the fault: held, no new target
                time.sleep(0.01)
            np.testing.assert_allclose(fw.targets, held)
            assert fw.mode_frames - modes_before <= 3  # no MotionCtrl_2 pulling the arm back once faulted
            with pytest.raises(PiperFault, match="not starting an episode"):
                robot.reset()
        finally:
            robot.close()
        assert not fw.enabled and fw.disable_heights[-1] < 0.05 and fw.fell_rad < 0.05


def test_fault_mid_run_is_in_the_result_file_and_on_the_console(tiny_checkpoint, tmp_path, capsys):
    import json

    from chi0.deploy.jobs import DeployConfig, run_deploy

    with fake_rig() as (fws, arms):
        spec = f"piper:left={arms['left']},right={arms['right']},interface=virtual,stale=0.3,hold=5,bus=5,speed=100"
        threading.Timer(1.5, lambda: fws[1].inject(arm_status=0x07, foc_bits={5: 0x10})).start()
        result = run_deploy(DeployConfig(policy=str(tiny_checkpoint), robot=spec, steps=2000, episodes=2, rate=50,
                                         inference="thread", max_delta=0.01, out=str(tmp_path)))
    assert "COLLISION_OCCURRED" in result["stopped"] and "arm right" in result["stopped"]
    assert len(result["episodes"]) == 1 and result["episodes"][0]["steps"] < 1000  # stopped, no second episode
    saved = json.loads((tmp_path / "deploy_result.json").read_text())
    assert saved["stopped"] == result["stopped"] == saved["episodes"][0]["stopped"]
    assert "stopped by the robot" in capsys.readouterr().err


def test_lost_bus_stops_the_run_instead_of_holding_to_the_end():
    from chi0.deploy import AsyncRuntime, make_buffer

    with fake_rig(n_arms=1, initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        robot = PiperRobot(rig_config(arms, bus_timeout_s=0.4, max_hold_s=10.0))
        try:
            start = robot.reset()["observation.state"]
            threading.Timer(0.5, fws[0].mute).start()
            t0 = time.monotonic()
            res = AsyncRuntime(TowardTarget(start), robot, make_buffer("smoothing"), rate_hz=50,
                               inference_rate_hz=10).run(max_steps=5000)
            assert time.monotonic() - t0 < 3.0 and res.steps < 150
            assert "CAN bus lost" in res.info["stopped"] and "no feedback" in res.info["stopped"]
        finally:
            robot.close()
        assert robot.stop_report["left"]["parked"] is False  # blind: where the arm is is unknown


def test_send_errors_stop_the_run():
    with fake_rig(n_arms=1) as (_fws, arms):
        robot = PiperRobot(rig_config(arms, max_send_errors=5, bus_timeout_s=5.0, max_hold_s=10.0, disable_timeout_s=0.5))
        try:
            start = robot.reset()["observation.state"]
            unplug_adapter(robot.arms[0])
            ticks = _run_until_done(robot, start)
            assert robot.done and "sends failed in a row" in robot.fault, robot.fault
            assert ticks <= 3  # five frames per tick: the second tick sees it
            assert robot.info["send_errors"] >= 5
        finally:
            robot.close()
        assert robot.stop_report["left"]["parked"] is False and "sends fail" in robot.stop_report["left"]["why"]


def test_stale_feedback_hold_longer_than_max_hold_stops():
    with fake_rig(n_arms=1) as (fws, arms):
        robot = PiperRobot(rig_config(arms, stale_after_s=0.1, max_hold_s=0.3, bus_timeout_s=5.0))
        try:
            start = robot.reset()["observation.state"]
            _run_until_done(robot, start, 0.2)
            fws[0].mute()
            t0 = time.monotonic()
            _run_until_done(robot, start)
            assert robot.done and "feedback stale for" in robot.fault
            assert 0.3 < time.monotonic() - t0 < 1.5
        finally:
            fws[0].mute(False)
            robot.close()


def test_camera_that_stops_delivering_frames_stops_the_run():
    with fake_rig(n_arms=1) as (_fws, arms):
        robot = PiperRobot(rig_config(arms, cameras={"top": "fake"}, camera_timeout_s=0.3))
        try:
            start = robot.reset()["observation.state"]
            _run_until_done(robot, start, 0.2)
            assert not robot.done
            robot.cameras["top"].freeze()  # unplugged: read() keeps returning the last frame
            _run_until_done(robot, start)
            assert robot.done and "camera 'top'" in robot.fault
        finally:
            robot.close()


def test_velocity_limit_from_the_last_command_sent_covers_callers_without_a_safety_layer():
    with fake_rig(n_arms=1) as (fws, arms):
        robot = PiperRobot(rig_config(arms, max_joint_speed_rad_s=1.0))
        try:
            start = robot.reset()["observation.state"]
            jump = start.copy()
            jump[0] += 0.8  # what the old driver sent in one tick after a hold
            seen = []
            for _ in range(10):
                robot.act(jump)
                seen.append(robot.arms[0].last_command[0])
                time.sleep(0.02)
            steps = np.diff(np.array([start[0], *seen]))
            assert steps.max() <= 1.0 * 2 / 50 + 1e-6  # ≤ max speed × (at most two periods)
            assert robot.info["rate_limited"] >= 5
            time.sleep(0.05)
            assert fws[0].targets[0] == pytest.approx(math.degrees(seen[-1]) * 1000, abs=1)
        finally:
            robot.close()


@pytest.mark.parametrize("percent", [20, 80])
def test_speed_percent_is_sent_and_shapes_the_motion(percent):
    with fake_rig(n_arms=1, initial_joints_mdeg=[0, 30_000, -30_000, 0, 0, 0]) as (fws, arms):
        robot = PiperRobot(rig_config(arms, speed_percent=percent))
        try:
            start = robot.reset()["observation.state"]
            assert fws[0].speed_percent == percent
            target = start.copy()
            target[0] += 0.6
            for _ in range(15):  # the driver ramps to the target in 0.2 s (3 rad/s)
                robot.act(target)
                time.sleep(0.02)
            moved = robot.arms[0].state()[0] - start[0]
            # the firmware caps joint speed at percent/100 × 3 rad/s: 20 % covers ≤ 0.6 rad/s × 0.3 s
            if percent == 20:
                assert moved < 0.3
            else:
                assert moved > 0.4
        finally:
            robot.close()


def test_firmware_limits_tighter_than_the_sdk_table_win():
    limits = [(-900, 900), (0, 1800), (-1700, 0), (-1000, 1000), (-700, 700), (-1200, 1200)]  # j1 ±90° (0.1°)
    with fake_rig(n_arms=1, limits_ddeg=limits) as (fws, arms):
        robot = PiperRobot(rig_config(arms))
        try:
            robot.reset()
            lo, hi = robot.action_limits
            assert hi[0] == pytest.approx(math.radians(90), abs=1e-4) and lo[0] == pytest.approx(-math.radians(90), abs=1e-4)
            assert hi[1] == pytest.approx(3.14, abs=1e-4)  # the SDK table is tighter there (3.14 < 180°)
            wild = robot.observe()["observation.state"].copy()
            wild[0] = 2.5
            for _ in range(80):
                robot.act(wild)
                time.sleep(0.01)
            assert fws[0].max_target_mdeg[0] <= 90_000 + 1
        finally:
            robot.close()


def test_motion_ctrl_2_is_resent_with_every_command():
    with fake_rig(n_arms=1) as (fws, arms):
        robot = PiperRobot(rig_config(arms))
        try:
            start = robot.reset()["observation.state"]
            before = fws[0].mode_frames
            for _ in range(20):
                robot.act(start)
                time.sleep(0.01)
            time.sleep(0.05)
            assert fws[0].mode_frames - before >= 20
        finally:
            robot.close()


def test_connect_refuses_an_arm_in_teach_mode_or_raised_in_a_quick_stop():
    with fake_rig(n_arms=1) as (fws, arms):
        fws[0].press_teach()
        with pytest.raises(PiperFault, match="teach mode") as err:
            PiperRobot(rig_config(arms)).reset()
        assert "\n" not in str(err.value)
        time.sleep(0.05)
        assert [e.kind for e in fws[0].events] == []  # never enabled
    with fake_rig(n_arms=1, initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        fws[0].press_estop()
        with pytest.raises(PiperFault, match="quick stop away from its rest pose"):
            PiperRobot(rig_config(arms)).reset()
        assert "enable" not in [e.kind for e in fws[0].events]


def test_an_arm_left_in_a_quick_stop_at_rest_is_reset_and_reconnects():
    with fake_rig(n_arms=1) as (fws, arms):
        robot = PiperRobot(rig_config(arms))
        robot.reset()
        robot.close()  # parked, quick stop, disabled: the firmware stays in its quick stop
        assert fws[0].estop
        again = PiperRobot(rig_config(arms))
        try:
            again.reset()
            assert fws[0].enabled and not fws[0].estop and "reset" in [e.kind for e in fws[0].events]
        finally:
            again.close()


def test_dry_run_reads_status_and_limits_without_enabling():
    with fake_rig(n_arms=2) as (fws, arms):
        out = piper_dry_run(rig_config(arms, cameras={"top": "fake"}))
        time.sleep(0.05)
    assert all(fw.events == [] and not fw.enabled for fw in fws)
    for arm in ("left", "right"):
        assert out[arm]["status"]["ctrl_mode"].startswith("STANDBY")
        assert out[arm]["firmware"] == "S-V1.7-3"
        assert out[arm]["firmware_limits_rad"][0] == pytest.approx([-2.618, 2.618], abs=1e-3)
        assert len(out[arm]["limits_rad"]) == 7 and out[arm]["faults"] == []
    assert out["cameras"] == {"top": [96, 128, 3]}


def test_sdk_version_is_one_the_pin_allows_and_the_tests_ran_against():
    from chi0.deploy.robots.piper_status import SDK_VERSIONS_TESTED, sdk_version

    assert sdk_version() in SDK_VERSIONS_TESTED


def test_cli_dry_run_prints_status_as_json(capsys):
    import json
    import signal

    from chi0.cli.main import main

    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with fake_rig(n_arms=1) as (fws, arms):
            code = main(["deploy", "--dry-run", "--robot", f"piper:left={arms['left']},interface=virtual,stale=0.3"])
            time.sleep(0.05)
            assert fws[0].events == []
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["left"]["channel"] == arms["left"] and out["left"]["status"]["arm_status"].startswith("NORMAL")


def test_a_fault_between_episodes_refuses_the_next_one():
    with fake_rig(n_arms=1) as (fws, arms):
        robot = PiperRobot(rig_config(arms))
        try:
            robot.reset()
            robot.end_episode()
            fws[0].press_teach()  # between episodes: no tick reads the status
            time.sleep(0.1)
            with pytest.raises(PiperFault, match="not starting an episode.*teach mode"):
                robot.reset()
        finally:
            robot.close()
