"""The real-robot event interface, driven by scripted events through the real recorder."""

from __future__ import annotations

import os

import numpy as np

from chi0.dagger.events import Event, InterventionSession, KeyboardEvents, ScriptedEvents, State
from chi0.dagger.recorder import EpisodeRecorder, features_from_observation
from chi0.data import open_dataset


class JointRobot:
    """A 14-joint position-controlled robot: the commanded target becomes the state next tick."""

    control_period = 0.02

    def __init__(self) -> None:
        self.q = np.zeros(14, np.float32)
        self.commands: list[np.ndarray] = []

    def observe(self) -> dict:
        return {"observation.state": self.q.copy(), "task": "fold"}

    def act(self, action: np.ndarray) -> None:
        self.commands.append(np.asarray(action).copy())
        self.q = np.asarray(action, np.float32).copy()


def test_pause_takeover_save_discard_resume(tmp_path):
    robot = JointRobot()
    feats = features_from_observation(robot.observe(), 14)
    rec = EpisodeRecorder(tmp_path / "real", fps=50, features=feats)
    events = ScriptedEvents({
        5: Event.PAUSE,            # policy ran ticks 0-4
        8: Event.TAKEOVER,         # held 5-7 (not recorded), human 8-11
        12: Event.SAVE,            # episode 0 = 5 policy + 4 human frames
        13: Event.RESUME,          # idle at 12 (held), policy 13-15
        16: Event.TAKEOVER,        # human 16-17
        18: Event.DISCARD,         # episode dropped
        20: Event.RESUME,          # policy 20-22
        23: [Event.SAVE, Event.QUIT],
    })
    session = InterventionSession(robot, rec, events, policy=lambda o: o["observation.state"] + 1,
                                  teleop=lambda o: o["observation.state"] - 10, task="fold")
    stats = session.run(100)
    assert session.state is State.STOPPED
    assert stats.saved == 2 and stats.discarded == 1
    ds = open_dataset(tmp_path / "real")
    assert ds.episode_lengths == [9, 3]
    np.testing.assert_array_equal(ds.episode(0)["intervention"], [0] * 5 + [1] * 4)
    np.testing.assert_array_equal(ds.episode(1)["intervention"], [0, 0, 0])
    # while paused the robot held its pose: the commands at ticks 5-7 equal the state after tick 4
    np.testing.assert_array_equal(robot.commands[5], robot.commands[4])
    np.testing.assert_array_equal(robot.commands[7], robot.commands[4])
    # recorded actions are what was executed: human turn subtracts 10 per tick
    ep = ds.episode(0)
    np.testing.assert_allclose(ep["action"][5] - ep["observation.state"][5], -10)
    assert ds.episode_info(0)["operator"] == "save"
    assert ("16", "takeover", "human") not in stats.log and (16, "takeover", "human") in stats.log


def test_ignored_events_do_not_change_state(tmp_path):
    robot = JointRobot()
    rec = EpisodeRecorder(tmp_path / "r2", fps=50, features=features_from_observation(robot.observe(), 14))
    session = InterventionSession(robot, rec, ScriptedEvents({0: Event.RESUME, 1: Event.SAVE, 2: Event.SAVE}),
                                  policy=lambda o: o["observation.state"], teleop=lambda o: o["observation.state"],
                                  task="fold")
    session.run(4)
    assert session.state is State.IDLE  # RESUME in POLICY ignored; second SAVE in IDLE ignored
    assert session.stats.saved == 1
    assert [e for _, e, _ in session.stats.log] == ["save"]


def test_keyboard_events_from_a_pipe():
    r, w = os.pipe()
    with os.fdopen(r, "rb", buffering=0) as rf:
        os.write(w, b"pxts")
        os.close(w)
        with KeyboardEvents(stream=rf) as kb:
            assert kb.poll() == [Event.PAUSE, Event.TAKEOVER, Event.SAVE]
