"""A 2-process CPU run through `accelerate launch` (gloo): it trains and both processes agree on the weights."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

SCRIPT = textwrap.dedent("""
    import json, sys
    import torch
    torch.set_num_threads(1)
    from accelerate.state import PartialState
    from chi0.policy import FlowMatchingPolicy, PolicyConfig
    from chi0.policy.checkpoint import write_safetensors
    from chi0.policy.synthetic import SyntheticChunkDataset
    from chi0.train import TrainConfig, fit

    out = sys.argv[1]
    torch.manual_seed(0)
    ds = SyntheticChunkDataset(32, chunk_length=8, env_dim=4)
    cfg = PolicyConfig(state_dim=14, action_dim=14, env_state_dim=4, chunk_length=8, dim=32, depth=1)
    model = FlowMatchingPolicy(cfg, ds.stats())
    init = {k: v.clone() for k, v in model.state_dict().items()}
    result = fit(model, ds, config=TrainConfig(steps=12, batch_size=8, lr=1e-3, warmup_steps=2, log_every=4,
                                               val_every=6, plot=False), out_dir=out, val_data=ds)
    state = PartialState()
    changed = max(float((v - init[k]).abs().max()) for k, v in result.model.state_dict().items())
    write_safetensors(f"{out}/rank{state.process_index}.safetensors", result.model.state_dict())
    with open(f"{out}/rank{state.process_index}.json", "w") as fh:
        json.dump({"world": state.num_processes, "backend": str(state.backend), "changed": changed,
                   "steps": result.steps}, fh)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_gloo_run_trains_and_processes_agree(tmp_path):
    script = tmp_path / "train_ddp.py"
    script.write_text(SCRIPT)
    out = tmp_path / "run"
    env = {**os.environ, "CHI0_NO_PROGRESS": "1", "OMP_NUM_THREADS": "1", "ACCELERATE_DISABLE_RICH": "1"}
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2", "--num_machines",
           "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(_free_port()),
           str(script), str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    infos = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert all(i["world"] == 2 and i["steps"] == 12 for i in infos), infos
    assert all("gloo" in i["backend"] for i in infos), infos
    assert infos[0]["changed"] > 1e-4  # it trained
    w0, w1 = (load_file(out / f"rank{r}.safetensors") for r in (0, 1))
    assert w0.keys() == w1.keys()
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    # only the main process wrote the run's files, and they describe 2 processes
    assert json.loads((out / "train_result.json").read_text())["processes"] == 2
    assert Path(out / "model.safetensors").is_file()
