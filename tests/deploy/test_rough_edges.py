"""New-user rough edges of `chi0 deploy`: a keyed server without a key is one line, progress is shown, a JSON
result is written without --out, and --steps is honoured beyond the task's own episode limit."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from chi0.cli.main import main

needs_sim = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="needs MuJoCo (chi0[sim])")


@pytest.fixture
def keyed_server(tiny_checkpoint):
    from chi0.deploy.serve.server import PolicyServer, ServerConfig
    from chi0.policy import load_policy

    server = PolicyServer(load_policy(tiny_checkpoint, seed=0),
                          ServerConfig(host="127.0.0.1", port=0, api_key="s3cret")).start()
    yield server
    server.stop()


@pytest.mark.parametrize("key, message", [(None, "needs an API key (HTTP 401); pass --api-key"),
                                          ("wrong", "rejected the API key (HTTP 401)")])
def test_keyed_server_without_the_key_is_a_one_line_error(keyed_server, capsys, monkeypatch, tmp_path, key, message):
    monkeypatch.delenv("CHI0_API_KEY", raising=False)
    args = ["deploy", "--policy", keyed_server.url, "--robot", "kinematic:14", "--steps", "5", "--out", str(tmp_path)]
    code = main(args + (["--api-key", key] if key else []))
    err = capsys.readouterr().err
    assert code == 1 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@needs_sim
def test_deploy_shows_progress_writes_json_by_default_and_honours_steps(tiny_checkpoint, tmp_path, capsys,
                                                                        monkeypatch):
    monkeypatch.delenv("CHI0_NO_PROGRESS", raising=False)
    monkeypatch.chdir(tmp_path)
    from chi0.deploy.ticks import env_step_limit
    from chi0.sim import SimRobot

    robot = SimRobot("transfer_cube")
    limit = env_step_limit(robot)
    robot.close()
    assert limit is not None
    steps = limit + 30
    assert main(["deploy", "--policy", str(tiny_checkpoint), "--robot", "sim:transfer_cube", "--latency", "0",
                 "--buffer", "sync", "--steps", str(steps)]) == 0
    out, err = capsys.readouterr()
    assert "deploy sim:transfer_cube episode 1/1" in err and "tick" in err  # the per-tick bar
    results = list(Path("runs/deploy").glob("*/deploy_result.json"))
    assert len(results) == 1 and f"result={results[0]}" in out
    result = json.loads(results[0].read_text())
    assert result["episodes"][0]["steps"] == steps  # not cut to the task's own limit
