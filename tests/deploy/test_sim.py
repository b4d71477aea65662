"""The deploy runtime on the MuJoCo benchmark: the simulated robot, the expert oracle, `chi0 deploy`."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytestmark = pytest.mark.sim


def test_oracle_chunks_solve_transfer_cube_through_smoothing_with_latency():
    from chi0.deploy import EpisodeConfig, make_buffer, robot_safety, run_simulated
    from chi0.eval.evidence import ExpertChunkPolicy
    from chi0.sim import SimRobot

    robot = SimRobot("transfer_cube", seed=0)
    robot.reset(seed=0)
    policy = ExpertChunkPolicy(robot, chunk_length=50, seed=0)
    res = run_simulated(policy, robot, make_buffer("smoothing"), safety=robot_safety(robot, 14, 0.2),
                        config=EpisodeConfig(delay=8, max_steps=300))
    robot.close()
    assert res.info["is_success"] and res.info["score"] == 100
    assert res.held[:8].all() and not res.held[8:].any()
    lo, hi = robot.action_limits
    assert np.all(res.actions >= lo - 1e-6) and np.all(res.actions <= hi + 1e-6)


def test_deploy_cli_runs_a_checkpoint_on_the_simulator(tiny_checkpoint, tmp_path):
    from chi0.cli.main import main
    from chi0.utils import read_json

    assert main(["deploy", "--policy", str(tiny_checkpoint), "--robot", "sim:transfer_cube", "--buffer",
                 "temporal_ensembling", "--latency", "4", "--steps", "25", "--out", str(tmp_path)]) == 0
    ep = read_json(tmp_path / "deploy_result.json")["episodes"][0]
    assert ep["steps"] == 25 and ep["held_ticks"] == 4 and "score" in ep and ep["chunks_integrated"] >= 5
