"""Every way a Piper run ends goes through the stop sequence: parked at rest, damped, disabled.

The fake firmware drops a disabled arm under gravity (`disable_heights`, `fell_rad`), so a driver
that disables a raised arm fails these tests; the old driver (disable on every stop) did.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from chi0.deploy.robots.piper import PiperRobot, piper_sdk_available

pytestmark = [
    pytest.mark.skipif(not piper_sdk_available(), reason="piper_sdk / python-can not installed (pip install 'chi0[piper]')"),
    pytest.mark.filterwarnings("ignore:The 'bustype' argument is deprecated:DeprecationWarning"),  # inside piper_sdk
]

from .piper_helpers import RAISED_MDEG, TowardTarget, fake_rig, rig_config  # noqa: E402

DROP_RAD = 0.05  # more than this between disable and the table is a drop


def _assert_parked_and_damped(fw) -> None:
    kinds = [e.kind for e in fw.events]
    assert kinds[-2:] == ["estop", "disable"], kinds  # quick stop (damped), then the disable
    assert not fw.enabled
    assert fw.disable_heights and fw.disable_heights[-1] < DROP_RAD, fw.disable_heights
    assert fw.fell_rad < DROP_RAD, fw.fell_rad


def test_close_with_the_arm_raised_parks_it_before_disabling():
    with fake_rig(initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        robot = PiperRobot(rig_config(arms))
        start = robot.reset()["observation.state"]
        target = start.copy()
        target[[1, 8]] += 0.2  # raise the shoulders further
        for _ in range(40):
            robot.act(target)
            time.sleep(0.01)
        assert min(fw.height_rad() for fw in fws) > 0.9  # mid-air
        robot.close()
        for fw in fws:
            _assert_parked_and_damped(fw)
        assert robot.stop_report == {a: {"parked": True, "damped": True, "disabled": True} for a in arms}
        robot.close()  # idempotent: nothing more is sent
        assert [e.kind for e in fws[0].events].count("disable") == 1


def test_exception_in_the_control_loop_parks():
    with fake_rig(n_arms=1, initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        with pytest.raises(ZeroDivisionError), PiperRobot(rig_config(arms)) as robot:
            state = robot.reset()["observation.state"]
            robot.act(state)
            _ = 1 / 0  # a bug in the caller's loop
        _assert_parked_and_damped(fws[0])


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread's error, on purpose
def test_uncaught_exception_in_another_thread_stops_the_run():
    from chi0.deploy import AsyncRuntime, make_buffer

    with fake_rig(n_arms=1, initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        robot = PiperRobot(rig_config(arms))
        try:
            start = robot.reset()["observation.state"]

            def buggy() -> None:
                time.sleep(0.3)
                raise RuntimeError("camera thread bug")

            threading.Thread(target=buggy, name="buggy", daemon=True).start()
            res = AsyncRuntime(TowardTarget(start + 0.05), robot, make_buffer("smoothing"), rate_hz=50,
                               inference_rate_hz=10).run(max_steps=2000)
            assert res.steps < 500  # stopped, not run to the end
            assert "uncaught RuntimeError in thread 'buggy'" in res.info["stopped"]
            assert robot.done
        finally:
            robot.close()
        _assert_parked_and_damped(fws[0])


def test_second_signal_during_the_stop_sequence_does_not_cut_it(caplog):
    with fake_rig(n_arms=1, initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        robot = PiperRobot(rig_config(arms, park_speed_rad_s=1.0, park_speed_percent=40))
        robot.reset()
        threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
        with caplog.at_level(logging.WARNING):
            robot.close()  # ~1 s of parking: the SIGINT lands in the middle
        assert any("SIGINT received during the stop sequence" in r.message for r in caplog.records)
        _assert_parked_and_damped(fws[0])


def test_disable_that_is_never_confirmed_is_reported_loudly(caplog):
    with fake_rig(n_arms=1) as (fws, arms):
        robot = PiperRobot(rig_config(arms, disable_timeout_s=0.4))
        robot.reset()
        fws[0].answer_enable = False  # the firmware stops taking enable/disable frames
        t0 = time.monotonic()
        with caplog.at_level(logging.ERROR):
            robot.close()
        assert time.monotonic() - t0 < 5.0
        assert robot.stop_report["left"]["disabled"] is False
        assert any("DID NOT CONFIRM DISABLED" in r.message for r in caplog.records)


def test_camera_that_fails_to_open_means_the_arms_are_never_enabled():
    with fake_rig(n_arms=1) as (fws, arms):
        robot = PiperRobot(rig_config(arms, cameras={"top": "fake", "wrist": "/dev/video_nope"}))
        with pytest.raises(ValueError, match="/dev/video_nope"):
            robot.reset()
        time.sleep(0.05)
        assert fws[0].events == [] and not fws[0].enabled


def test_camera_names_must_match_the_checkpoint():
    from chi0.deploy.jobs import check_cameras
    from chi0.policy.protocol import PolicyMetadata

    class Policy:
        metadata = PolicyMetadata(action_dim=14, chunk_length=10, cameras=("top", "wrist"))

    robot = PiperRobot(rig_config({"left": "x", "right": "y"}, cameras={"top": "fake", "cam_wrist": "fake"}))
    with pytest.raises(ValueError, match=r"missing observation\.images\.wrist"):
        check_cameras(robot, Policy())
    check_cameras(PiperRobot(rig_config({"left": "x"}, cameras={"top": "fake", "wrist": "fake"})), Policy())


def test_sigterm_mid_run_stops_like_sigint(tmp_path: Path):
    script = tmp_path / "run.py"
    report = tmp_path / "report.json"
    script.write_text(textwrap.dedent(f"""
        import json, sys, time
        sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
        from piper_helpers import RAISED_MDEG, TowardTarget, fake_rig, rig_config
        from chi0.deploy import AsyncRuntime, make_buffer
        from chi0.deploy.robots.piper import PiperRobot
        with fake_rig(initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
            try:
                with PiperRobot(rig_config(arms)) as robot:  # no SIGTERM handler of our own: the driver's
                    start = robot.reset()["observation.state"]
                    print("running", flush=True)
                    AsyncRuntime(TowardTarget(start + 0.1), robot, make_buffer("smoothing"), rate_hz=50,
                                 inference_rate_hz=10).run(max_steps=100000)
            except KeyboardInterrupt as exc:
                time.sleep(0.1)
                json.dump({{"exc": type(exc).__name__, "events": [[e.kind for e in fw.events] for fw in fws],
                           "heights": [fw.disable_heights for fw in fws], "fell": [fw.fell_rad for fw in fws]}},
                          open({str(report)!r}, "w"))
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.stdout.readline().strip() == "running"
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    out = json.loads(report.read_text())
    assert out["exc"] == "Terminated"
    assert all(ev[-2:] == ["estop", "disable"] for ev in out["events"])
    assert all(h[-1] < DROP_RAD for h in out["heights"]) and max(out["fell"]) < DROP_RAD


def test_episodes_of_one_run_share_one_connection_and_hold_between(tiny_checkpoint, tmp_path):
    from chi0.deploy.jobs import DeployConfig, run_deploy

    with fake_rig(initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        spec = (f"piper:left={arms['left']},right={arms['right']},interface=virtual,stale=0.3,hold=5,bus=5,"
                f"speed=100,park_speed=3,park_percent=100")
        result = run_deploy(DeployConfig(policy=str(tiny_checkpoint), robot=spec, steps=40, episodes=3, rate=50,
                                         inference="thread", max_delta=0.01, out=str(tmp_path)))
        time.sleep(0.05)
    assert [ep["steps"] for ep in result["episodes"]] == [40, 40, 40] and result["stopped"] is None
    for fw in fws:
        kinds = [e.kind for e in fw.events]
        assert kinds.count("enable") == 1 and kinds.count("disable") == 1, kinds  # never re-enabled between
        _assert_parked_and_damped(fw)
        assert fw.commands >= 3 * 3 * 40


def test_end_of_run_leaves_no_arm_enabled_even_when_parking_is_impossible():
    """An arm in teach mode cannot be driven: the quick stop lowers it (damped), then it is disabled."""
    with fake_rig(n_arms=1, initial_joints_mdeg=RAISED_MDEG) as (fws, arms):
        robot = PiperRobot(rig_config(arms))
        robot.reset()
        fws[0].press_teach()
        time.sleep(0.1)
        robot.close()
        assert robot.stop_report["left"]["parked"] is False and "teach" in robot.stop_report["left"]["why"]
        _assert_parked_and_damped(fws[0])  # sank under damping before the disable
        np.testing.assert_array_less(np.abs(fws[0].joints[[1, 2, 4]]), 3000)  # at the table (0.001°)
