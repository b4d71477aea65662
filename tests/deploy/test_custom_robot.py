"""docs/deploy.md's ARX X5 example — a lab's own `Robot` — run as written against the runtime.

ARX's SDK is not on the package index, so a stand-in `arx5_interface` module (two methods of state,
one of command, one of stop; joints that follow commands with a first-order lag) takes its place.
"""

from __future__ import annotations

import re
import sys
import types
from pathlib import Path
from typing import ClassVar

import numpy as np

from chi0.deploy import AsyncRuntime, make_buffer
from chi0.deploy.episode import robot_safety
from chi0.deploy.jobs import check_action_dim

from .piper_helpers import TowardTarget

DOC = Path(__file__).resolve().parents[2] / "docs" / "deploy.md"


def _example_source() -> str:
    text = DOC.read_text()
    m = re.search(r"<!-- example: arx_x5 -->\s*```python\n(.*?)```", text, re.S)
    assert m, "docs/deploy.md lost its ARX X5 example"
    return m.group(1)


class _JointState:
    def __init__(self, dof: int) -> None:
        self._pos = np.zeros(dof)
        self.gripper_pos = 0.0

    def pos(self) -> np.ndarray:
        return self._pos


class _Controller:
    instances: ClassVar[list[_Controller]] = []

    def __init__(self, model: str, interface: str) -> None:
        self.model, self.interface = model, interface
        self.state, self.cmd = _JointState(6), _JointState(6)
        self.commands: list[np.ndarray] = []
        self.damped = False
        _Controller.instances.append(self)

    def get_joint_state(self) -> _JointState:
        a = 0.3  # first-order lag per read
        self.state._pos += a * (self.cmd._pos - self.state._pos)
        self.state.gripper_pos += a * (self.cmd.gripper_pos - self.state.gripper_pos)
        return self.state

    def set_joint_cmd(self, js: _JointState) -> None:
        self.cmd = js
        self.commands.append(np.append(js.pos().copy(), js.gripper_pos))

    def set_to_damping(self) -> None:
        self.damped = True


def _load_example(monkeypatch) -> types.ModuleType:
    sdk = types.ModuleType("arx5_interface")
    sdk.Arx5JointController = _Controller
    sdk.JointState = _JointState
    monkeypatch.setitem(sys.modules, "arx5_interface", sdk)
    module = types.ModuleType("arx_x5_example")
    exec(compile(_example_source(), str(DOC), "exec"), module.__dict__)
    return module


def test_docs_arx_x5_robot_runs_against_the_runtime(monkeypatch):
    _Controller.instances.clear()
    ex = _load_example(monkeypatch)
    robot = ex.ArxX5Robot(task="fold the towel")
    start = robot.reset()["observation.state"]
    assert start.shape == (14,) and [c.interface for c in _Controller.instances] == ["can0", "can1"]
    target = start.copy()
    target[[0, 7]] = [0.5, -0.5]
    target[[6, 13]] = [0.5, 0.25]
    policy = TowardTarget(target, chunk_length=20)
    check_action_dim(robot, policy)
    res = AsyncRuntime(policy, robot, make_buffer("smoothing"), safety=robot_safety(robot, 14, 0.05), rate_hz=50,
                       inference_rate_hz=10).run(max_steps=100)
    assert res.summary()["steps"] == 100 and policy.calls >= 5
    left, right = _Controller.instances
    assert abs(left.commands[-1][0] - 0.5) < 0.02 and abs(right.commands[-1][0] + 0.5) < 0.02
    assert abs(left.commands[-1][6] - 0.5 * ex.ARX_X5_GRIPPER_WIDTH_M) < 1e-3
    # its own guards: limits clipped, NaN never sent
    n = len(left.commands)
    robot.act(np.full(14, 99.0, np.float32))
    assert left.commands[-1][0] <= ex.ARX_X5_LIMITS[1][0] + 1e-6
    robot.act(np.full(14, np.nan, np.float32))
    assert len(left.commands) == n + 1
    robot.close()
    assert left.damped and right.damped


def test_docs_arx_x5_robot_refuses_a_one_arm_policy(monkeypatch):
    import pytest

    ex = _load_example(monkeypatch)
    with pytest.raises(ValueError, match="action_dim 7"):
        check_action_dim(ex.ArxX5Robot(), TowardTarget(np.zeros(7, np.float32)))
