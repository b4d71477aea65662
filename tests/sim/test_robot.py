"""`chi0.sim.robot`: the one sim-robot adapter — period, limits, prompt default, step and reset.

`HostedSimRobot` (the same over an env in a worker) is checked where its workers pay for their start:
`tests/eval/test_batched.py` runs trials with env workers and asserts the in-process records.
"""

from __future__ import annotations

import numpy as np

from chi0.keys import STATE_KEY
from chi0.sim import TASK_PROMPTS, SimRobot, make_env


def test_sim_robot_is_the_env_behind_the_robot_interface():
    env = make_env("transfer_cube", max_steps=5)
    robot = SimRobot("transfer_cube", env=env, seed=3)
    assert robot.control_period == 1.0 / env.metadata["render_fps"]
    lo, hi = robot.action_limits
    np.testing.assert_array_equal(lo, env.action_space.low.astype(np.float32))
    np.testing.assert_array_equal(hi, env.action_space.high.astype(np.float32))
    obs = robot.observe()  # first look resets with the robot's seed
    assert obs["task"] == TASK_PROMPTS["transfer_cube"] and "task" not in robot.last_obs
    assert SimRobot("transfer_cube", env=env, prompt="grab it").observe()["task"] == "grab it"
    while not robot.done:
        robot.act(obs[STATE_KEY])  # hold the pose until the env's step limit
    assert robot.steps == 5 and robot.truncated and not robot.terminated
    robot.reset(seed=3)
    assert robot.steps == 0 and not robot.done
