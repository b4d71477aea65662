"""`--indicator positive|negative|none` and `--cfg-scale W` on serve, deploy and eval sim; an advantage-conditioned
checkpoint defaults to positive (as the paper deploys it) and every run says which indicator it uses."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time

import numpy as np
import pytest

from chi0.cli.main import main
from chi0.deploy.indicator import resolve_indicator
from chi0.policy.protocol import PolicyMetadata

needs_sim = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="needs MuJoCo (chi0[sim])")


class _Meta:
    def __init__(self, conditioned: bool) -> None:
        self.metadata = PolicyMetadata(action_dim=14, chunk_length=4, extra={"advantage_conditioned": conditioned})


@pytest.mark.parametrize("conditioned, requested, expected", [
    (True, None, "positive"), (False, None, None), (True, "none", None), (True, "negative", "negative"),
    (False, "positive", "positive")])
def test_resolve_indicator(conditioned, requested, expected):
    indicator, note = resolve_indicator(_Meta(conditioned), requested)
    assert indicator == expected and note.startswith(f"advantage indicator: {expected or 'none'}")
    with pytest.raises(ValueError, match="--indicator"):
        resolve_indicator(_Meta(conditioned), "maybe")


@pytest.fixture(scope="module")
def sa_checkpoint(tmp_path_factory):
    import torch

    from chi0.policy import FlowMatchingPolicy, PolicyConfig, save_checkpoint

    torch.manual_seed(0)
    model = FlowMatchingPolicy(PolicyConfig(chunk_length=10, dim=32, depth=1, heads=2, num_steps=2,
                                            advantage_conditioned=True))
    with torch.no_grad():
        model.indicator_emb.weight.mul_(20)  # make the indicator matter, as a trained one does
    path = tmp_path_factory.mktemp("sa") / "ckpt"
    save_checkpoint(model, path)
    return path


def test_cfg_scale_reaches_the_sampler(sa_checkpoint):
    from chi0.deploy.jobs import load_any_policy

    obs = {"observation.state": np.zeros(14, np.float32), "task": ""}
    plain = load_any_policy(str(sa_checkpoint), seed=0).predict_chunk(obs, indicator="positive")
    guided = load_any_policy(str(sa_checkpoint), seed=0, cfg_scale=3.0)
    assert guided.cfg_scale == 3.0
    assert not np.allclose(guided.predict_chunk(obs, indicator="positive"), plain)
    with pytest.raises(ValueError, match="samples on the server"):
        from chi0.deploy.jobs import DeployConfig, run_deploy

        run_deploy(DeployConfig(policy="ws://127.0.0.1:1", cfg_scale=2.0))


@needs_sim
def test_eval_sim_defaults_to_positive_and_records_it(sa_checkpoint, tmp_path, capsys):
    from chi0.eval.records import read_records

    out = tmp_path / "r.jsonl"
    assert main(["eval", "sim", "--policy", str(sa_checkpoint), "--trials", "1", "--max-steps", "10",
                 "--out", str(out)]) == 0
    assert "eval sim: advantage indicator: positive (the checkpoint is advantage-conditioned" in capsys.readouterr().out
    assert main(["eval", "sim", "--policy", str(sa_checkpoint), "--trials", "1", "--max-steps", "10",
                 "--indicator", "none", "--cfg-scale", "2", "--out", str(out)]) == 0
    assert "advantage indicator: none (unconditioned, although" in capsys.readouterr().out
    assert [r.extra["indicator"] for r in read_records(out)] == ["positive", "none"]


@needs_sim
def test_deploy_defaults_to_positive_and_reports_it(sa_checkpoint, tmp_path, capsys):
    import json

    assert main(["deploy", "--policy", str(sa_checkpoint), "--robot", "sim:transfer_cube", "--latency", "0",
                 "--steps", "10", "--indicator", "negative", "--cfg-scale", "1.5", "--out", str(tmp_path)]) == 0
    assert "deploy: advantage indicator: negative" in capsys.readouterr().out
    assert json.loads((tmp_path / "deploy_result.json").read_text())["indicator"] == "negative"
    assert main(["deploy", "--policy", str(sa_checkpoint), "--robot", "sim:transfer_cube", "--latency", "0",
                 "--steps", "10", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "deploy_result.json").read_text())["indicator"] == "positive"


def test_serve_prints_the_default_indicator(sa_checkpoint):
    proc = subprocess.Popen([sys.executable, "-m", "chi0", "serve", "--policy", str(sa_checkpoint), "--port", "0",
                             "--cfg-scale", "2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "ws://" in line:
                break
        text = "".join(lines)
        assert "chi0 serve: advantage indicator: positive" in text, text
    finally:
        proc.terminate()
        proc.wait(timeout=30)
