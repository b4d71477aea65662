"""Standard DAgger with a human on the fake Piper rig: a scripted key sequence, a fake leader arm."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

from chi0.deploy.robots.piper import PiperConfig, PiperRobot, piper_sdk_available

needs_piper = pytest.mark.skipif(not piper_sdk_available(),
                                 reason="piper_sdk / python-can not installed (pip install 'chi0[piper]')")
pytestmark = pytest.mark.filterwarnings("ignore:The 'bustype' argument is deprecated:DeprecationWarning")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy"))
from piper_helpers import TowardTarget, fresh_channels  # noqa: E402

LEADER_POSE_MDEG = [20_000, 60_000, -40_000, 10_000, -10_000, 30_000]


def _rig(n_leader_arms: int = 2):
    from chi0.deploy.robots.piper_fake import FakePiperFirmware

    follow = fresh_channels(2)
    lead = fresh_channels(n_leader_arms)
    fws = [FakePiperFirmware(ch, rate_hz=100.0).start() for ch in follow]  # 100 Hz: SDK parsing stays fed
    leaders = [FakePiperFirmware(ch, rate_hz=100.0, leader=True, initial_joints_mdeg=LEADER_POSE_MDEG).start()
               for ch in lead]
    for fw in leaders:
        fw.gripper = 50_000.0
    # stale/hold/bus limits for Python-thread fake firmware on a loaded machine (the driver stops a
    # run whose feedback stays stale past max_hold_s; the real arm's defaults are 0.1/0.5/0.5 s)
    loose = {"stale_after_s": 0.3, "max_hold_s": 10.0, "bus_timeout_s": 10.0}
    robot = PiperRobot(PiperConfig(arms=dict(zip(("left", "right"), follow)), interface="virtual", **loose))
    teleop = PiperRobot(PiperConfig(arms=dict(zip(("left", "right"), lead)), interface="virtual", leader=True,
                                    **loose))
    return fws, leaders, robot, teleop


@needs_piper
def test_scripted_session_labels_interventions_and_keys_decide_the_episode(tmp_path):
    from chi0.dagger.events import Event, ScriptedEvents
    from chi0.dagger.human import HumanDaggerConfig, collect_human
    from chi0.data import open_dataset
    from chi0.recipe.parts import make_wallclock_runner

    fws, leaders, robot, teleop = _rig()
    try:
        start = np.deg2rad(np.array([0, 30_000, -30_000, 0, 0, 0]) / 1000)
        target = np.concatenate([start, [0.0], start, [0.0]]).astype(np.float32)
        target[[0, 7]] = [-0.3, 0.3]
        policy = TowardTarget(target, chunk_length=20)
        # ticks are counted across episodes: ep0 = polls 0..60, ep1 = 61..71, ep2 = 72..87
        keys = ScriptedEvents({10: Event.TAKEOVER, 40: Event.TAKEOVER, 60: Event.SAVE, 71: Event.DISCARD,
                               87: Event.FAIL})
        cfg = HumanDaggerConfig(episodes=3, max_steps=500, prompt="fold the towel", max_delta=0.05)
        out = tmp_path / "human"
        result = collect_human(out, robot, teleop, policy, make_wallclock_runner(rate=50, inference_rate=10),
                               cfg, events=keys)
        time.sleep(0.05)  # the firmware reads the disable frames
    finally:
        for fw in fws + leaders:
            fw.stop()
    assert [ep["outcome"] for ep in result["episodes"]] == ["success", "discard", "failure"]
    assert result["episodes_saved"] == 2 and result["episodes_discarded"] == 1
    ds = open_dataset(out)
    assert ds.num_episodes == 2
    ep0 = ds.episode(0)
    flags = ep0["intervention"].reshape(-1)
    assert flags.shape[0] == 60
    np.testing.assert_array_equal(flags, (np.arange(60) >= 10) & (np.arange(60) < 40))
    assert ds.episode(1)["intervention"].sum() == 0
    # while the human drives, commands ramp (≤ max_delta per tick) toward the leader arm's pose
    actions = ep0["action"]
    assert np.abs(np.diff(actions, axis=0)).max() <= 0.05 + 1e-6
    lead_j1 = np.deg2rad(LEADER_POSE_MDEG[0] / 1000)
    assert abs(actions[39, 0] - lead_j1) < abs(actions[9, 0] - lead_j1)
    assert actions[39, 6] == pytest.approx(50_000 / 70_000, abs=0.02)  # the leader's gripper
    assert all(not fw.enabled for fw in fws)  # the robot was disabled at the end
    assert all(fw.events == [] for fw in leaders)  # the leader arm was never enabled or commanded


@needs_piper
def test_teleop_with_a_different_joint_count_is_refused_before_motion(tmp_path):
    from chi0.dagger.events import ScriptedEvents
    from chi0.dagger.human import HumanDaggerConfig, collect_human
    from chi0.recipe.parts import make_wallclock_runner

    fws, leaders, robot, teleop = _rig(n_leader_arms=1)
    try:
        with pytest.raises(ValueError, match="7 joint values.*14-d"):
            collect_human(tmp_path / "x", robot, teleop, TowardTarget(np.zeros(14, np.float32)),
                          make_wallclock_runner(rate=50), HumanDaggerConfig(episodes=1, prompt="x"),
                          events=ScriptedEvents({}))
        time.sleep(0.05)
        assert all(fw.events == [] and fw.commands == 0 for fw in fws)
    finally:
        for fw in fws + leaders:
            fw.stop()


def test_robot_signals_count_failed_grasps_and_detect_no_motion():
    from chi0.dagger.detect import DetectorConfig, FailureDetector, RobotSignals

    det = FailureDetector(DetectorConfig(patience=10_000, max_failed_grasps=2), signals=RobotSignals(grippers=(0,)))

    def obs(g):
        return {"observation.state": np.array([g, float(np.random.default_rng(int(g * 1e3)).random())])}

    seq = [0.0, 0.0, 1.0, 0.2, 0.01, 0.01, 0.01, 1.0, 0.2, 0.02, 1.0]  # starts closed: no attempt; then two misses
    assert [det.update(obs(g), {}) for g in seq] == [None] * 11 and det.failed_grasps == 2
    # a grasp that holds something (stays between empty and closed) ends the run of failures
    for g in [0.2] + [0.15] * 10 + [1.0]:
        det.update(obs(g), {})
    assert det.failed_grasps == 0
    for g in [0.2, 0.01, 1.0] * 3:
        reason = det.update(obs(g), {})
    assert reason == "failed_grasps"

    still = FailureDetector(DetectorConfig(patience=5, min_net_motion=0.05), signals=RobotSignals(grippers=(0,)))
    wiggle = [{"observation.state": np.array([1.0, 0.01 * (t % 2)])} for t in range(8)]
    assert [still.update(o, {}) for o in wiggle][-1] == "no_progress"
    moving = FailureDetector(DetectorConfig(patience=5, min_net_motion=0.05), signals=RobotSignals(grippers=(0,)))
    assert all(moving.update({"observation.state": np.array([1.0, 0.1 * t])}, {}) is None for t in range(20))


@needs_piper
def test_cli_human_dagger_with_keys_on_stdin(tmp_path, monkeypatch):
    import os
    import threading

    import torch

    from chi0.cli.main import main
    from chi0.data import open_dataset
    from chi0.policy import FlowMatchingPolicy, PolicyConfig, save_checkpoint, unit_stats

    torch.set_num_threads(1)
    stats = unit_stats(14)
    ckpt = tmp_path / "ckpt"
    save_checkpoint(FlowMatchingPolicy(PolicyConfig(state_dim=14, action_dim=14, chunk_length=10, dim=32, depth=1,
                                                    heads=2, num_steps=2), stats=stats), ckpt)
    fws, leaders, robot, teleop = _rig()
    spec = "piper:" + ",".join(f"{k}={v}" for k, v in robot.config.arms.items()) + ",interface=virtual,stale=0.3,hold=10,bus=10"
    lead = "piper:" + ",".join(f"{k}={v}" for k, v in teleop.config.arms.items()) + ",interface=virtual,leader=1,stale=0.3"
    r, w = os.pipe()
    monkeypatch.setattr(sys, "stdin", os.fdopen(r, "r"))

    def operator() -> None:  # the human: once the arm moves, take over, hand back, call it a success
        deadline = time.monotonic() + 60
        for key in (" ", " ", "s"):  # each key 20 control ticks (3 joint frames each) after the last
            target = fws[0].commands + 60
            while fws[0].commands < target and time.monotonic() < deadline:
                time.sleep(0.005)
            os.write(w, key.encode())

    threading.Thread(target=operator, daemon=True).start()
    try:
        code = main(["dagger", "collect", "--mode", "standard", "--robot", spec, "--teleop", lead,
                     "--policy", str(ckpt), "--out", str(tmp_path / "d"), "--episodes", "1", "--prompt", "fold the towel"])
        time.sleep(0.05)
    finally:
        for fw in fws + leaders:
            fw.stop()
    assert code == 0
    ds = open_dataset(tmp_path / "d")
    flags = ds.episode(0)["intervention"].reshape(-1)
    assert ds.num_episodes == 1 and 0 < flags.sum() < flags.size  # both the policy and the human drove
    assert not any(fw.enabled for fw in fws)


def test_estimator_judges_progress_for_the_robot_detector(tmp_path):
    import torch

    from chi0.advantage.model import AdvantageEstimator, EstimatorConfig, save_estimator
    from chi0.dagger.detect import DetectorConfig, FailureDetector, RobotSignals
    from chi0.recipe.parts import estimator_advantage_fn

    torch.manual_seed(0)
    model = AdvantageEstimator(EstimatorConfig(variant="stage", state_dim=14, num_stages=2, hidden_dim=16, depth=1))
    save_estimator(model, tmp_path / "est")
    fn = estimator_advantage_fn(tmp_path / "est")
    a = {"observation.state": np.zeros(14, np.float32)}
    b = {"observation.state": np.linspace(-1, 1, 14, dtype=np.float32)}
    with torch.no_grad():
        want = float(model.eval().advantage({"state": torch.zeros(1, 14)},
                                            {"state": torch.from_numpy(b["observation.state"])[None]},
                                            torch.zeros(1))[0])
    assert fn(a, b) == pytest.approx(want, abs=1e-6) and -1 <= fn(a, b) <= 1
    with pytest.raises(KeyError, match="observation.state"):
        fn({}, b)
    # the detector asks it, every `advantage_every` ticks, about the observation `patience` ticks back
    threshold = fn(a, b) + 1.0  # above anything it predicts: never enough progress
    det = FailureDetector(DetectorConfig(patience=3, advantage_every=1, min_advance=threshold),
                          advantage_fn=fn, signals=RobotSignals())
    out = [det.update(b if t % 2 else a, {}) for t in range(6)]
    assert out[:3] == [None] * 3 and out[3] == "no_progress"
