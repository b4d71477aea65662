"""`chi0 merge --loss MODULE:FUNCTION`: validation-driven strategies for any checkpoint format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from chi0.arithmetic import MergeConfig, run_merge
from chi0.arithmetic.strategies import inverse_loss_weights
from chi0.cli.main import main

HOOK = Path(__file__).with_name("hook_linear.py")
S, A = 4, 3
W_TRUE = torch.arange(A * S, dtype=torch.float32).reshape(A, S) / 10


@pytest.fixture
def linear_setup(tmp_path):
    """A validation dataset where action = W_TRUE·state, and candidates W_TRUE + noise of growing size."""
    from chi0.data import create_dataset

    rng = np.random.default_rng(0)
    vec = lambda n: {"dtype": "float32", "shape": [n], "names": None}  # noqa: E731
    w = create_dataset(tmp_path / "val", fps=10, features={"observation.state": vec(S), "action": vec(A)})
    for _ in range(3):
        for _t in range(20):
            s = rng.normal(size=S).astype(np.float32)
            w.add_frame({"observation.state": s, "action": (W_TRUE.numpy() @ s).astype(np.float32), "task": "t"})
        w.save_episode()
    w.finalize()
    g = torch.Generator().manual_seed(1)
    cands = []
    for i, size in enumerate((0.1, 0.5, 1.0)):
        root = tmp_path / f"cand{i}"
        root.mkdir()
        save_file({"w": W_TRUE + size * torch.randn(A, S, generator=g)}, str(root / "model.safetensors"))
        cands.append(root)
    return tmp_path / "val", cands


def test_cli_loss_hook_drives_every_strategy_for_a_plain_safetensors_format(linear_setup, tmp_path):
    val, cands = linear_setup
    out = tmp_path / "merged"
    code = main(["merge", "--candidates", *map(str, cands), "--val", str(val), "--loss", f"{HOOK}:linear_loss",
                 "--chunk-length", "3", "--strategy", "average", "inverse_loss", "greedy", "gradient_descent",
                 "--iterations", "20", "--num-batches", "3", "--batch-size", "8", "--out", str(out)])
    assert code == 0
    report = json.loads((out / "merge_report.json").read_text())
    losses = [c["loss"] for c in report["candidates"]]
    assert losses[0] < losses[1] < losses[2]  # closer to the truth, lower validation loss
    assert report["validation"]["loss"] == f"{HOOK}:linear_loss"
    by = {e["strategy"]: e for e in report["strategies"]}
    np.testing.assert_allclose(by["inverse_loss"]["alpha"], inverse_loss_weights(losses), rtol=1e-9)
    assert by["gradient_descent"]["merged_loss"] < by["average"]["merged_loss"]
    # the reported loss is the written file's: recompute with the merged weights
    merged_w = load_file(str(out / "gradient_descent" / "model.safetensors"))["w"]
    mix = sum(a * load_file(str(c / "model.safetensors"))["w"].double()
              for a, c in zip(by["gradient_descent"]["alpha"], cands))
    torch.testing.assert_close(merged_w.double(), mix, rtol=1e-6, atol=1e-6)


def test_hook_sees_the_same_fixed_batches_and_noise_every_call(linear_setup, tmp_path):
    import importlib.util

    val, cands = linear_setup
    spec = importlib.util.spec_from_file_location("hook_linear", HOOK)
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    seen = []

    def recording(state, batches, context):
        seen.append((tuple(context.batch_indices), [b["action"].clone() for b in batches],
                     [n.clone() for n in context.noise]))
        return hook.linear_loss(state, batches, context)

    run_merge(cands, tmp_path / "m", MergeConfig(strategies=["greedy"], chunk_length=3, num_batches=2,
                                                 batch_size=8, loss=recording), val=val)
    full = [s for s in seen if s[0] == (0, 1)]
    assert len(full) >= 4  # three candidates and at least one mix
    for _, actions, noise in full[1:]:
        assert all(torch.equal(a, b) for a, b in zip(actions, full[0][1]))
        assert all(torch.equal(a, b) for a, b in zip(noise, full[0][2]))


def test_float_hook_with_gradient_descent_is_a_clear_error(linear_setup, tmp_path):
    val, cands = linear_setup
    with pytest.raises(ValueError, match="differentiable torch scalar"):
        run_merge(cands, tmp_path / "m", MergeConfig(strategies=["gradient_descent"], chunk_length=3, num_batches=2,
                                                     loss=f"{HOOK}:float_loss"), val=val)
    assert not (tmp_path / "m").exists()
    # inverse_loss needs only values: a float hook is enough
    report = run_merge(cands, tmp_path / "m", MergeConfig(strategies=["inverse_loss"], chunk_length=3,
                                                           num_batches=2, loss=f"{HOOK}:float_loss"), val=val)
    assert report["strategies"][0]["merged_loss"] is not None


@pytest.mark.parametrize("spec, message", [("nocolon", "MODULE:FUNCTION"), ("chi0.nope:f", "cannot import"),
                                           ("chi0.arithmetic:nope", "no function 'nope'")])
def test_bad_loss_spec_is_one_line(linear_setup, tmp_path, capsys, spec, message):
    val, cands = linear_setup
    code = main(["merge", "--candidates", *map(str, cands), "--val", str(val), "--loss", spec, "--chunk-length", "3",
                 "--strategy", "inverse_loss", "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert code == 1 and message in err and "Traceback" not in err
