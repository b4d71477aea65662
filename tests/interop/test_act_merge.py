"""Validation-driven merges of LeRobot ACT checkpoints (`--loss chi0.arithmetic.lerobot_act:act_loss`), end to
end in the LeRobot 0.4.4 side venv, and the merged folder loads back in LeRobot with mixed statistics.

The two candidates are trained by LeRobot itself (`side/train_act.py`) from one init on two chi0-written
datasets whose state/action distributions differ, so their normaliser statistics differ too.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file

from chi0.arithmetic.strategies import inverse_loss_weights

from .act_data import write_act_dataset
from .side_venv import run_side

pytestmark = pytest.mark.slow
PRE = "policy_preprocessor_step_3_normalizer_processor.safetensors"
POST = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"


@pytest.fixture(scope="module")
def act_merge(tmp_path_factory, lerobot_python) -> tuple[Path, list[Path], Path]:
    root = tmp_path_factory.mktemp("act")
    a = write_act_dataset(root / "data_a", scale=1.0, offset=0.0, seed=1)
    b = write_act_dataset(root / "data_b", scale=2.0, offset=0.5, seed=2)
    val = write_act_dataset(root / "val", scale=1.5, offset=0.25, seed=3, episodes=2)
    cands = []
    for name, data in (("act_a", a), ("act_b", b)):
        res = run_side("train_act.py", str(data), str(root / name), "--steps", "40", "--seed", "0")
        assert res["last_loss"] < res["first_loss"]
        cands.append(root / name)
    out = root / "merged"
    run_side("-m chi0", "merge", "--candidates", *map(str, cands), "--val", str(val), "--loss",
             "chi0.arithmetic.lerobot_act:act_loss", "--strategy", "inverse_loss", "greedy", "gradient_descent",
             "--iterations", "4", "--num-batches", "2", "--batch-size", "8", "--out", str(out))
    return out, cands, val


def test_inverse_loss_greedy_and_gradient_descent_run_on_act_losses(act_merge):
    out, _cands, _val = act_merge
    report = json.loads((out / "merge_report.json").read_text())
    assert report["validation"]["loss"] == "chi0.arithmetic.lerobot_act:act_loss"
    losses = [c["loss"] for c in report["candidates"]]
    assert all(np.isfinite(losses)) and losses[0] != losses[1] and {c["format"] for c in report["candidates"]} == {"lerobot"}
    by = {e["strategy"]: e for e in report["strategies"]}
    np.testing.assert_allclose(by["inverse_loss"]["alpha"], inverse_loss_weights(losses), rtol=1e-9)
    assert by["greedy"]["merged_loss"] <= min(losses) + 1e-9  # greedy starts from the best single candidate
    assert all(np.isfinite(e["merged_loss"]) for e in report["strategies"])


@pytest.mark.parametrize("strategy", ["inverse_loss", "greedy"])
def test_merged_act_loads_back_in_lerobot_with_mixture_statistics(act_merge, strategy):
    out, cands, val = act_merge
    report = json.loads((out / "merge_report.json").read_text())
    alpha = next(e["alpha"] for e in report["strategies"] if e["strategy"] == strategy)
    got = run_side("load_policy.py", str(out / strategy), str(val))
    assert got["shape"] == [1, 10, 14] and got["finite"]
    norm = got["stats"]["NormalizerProcessorStep"]
    sa, sb = (load_file(str(c / PRE)) for c in cands)
    for feat in ("observation.state", "action"):
        ma, mb = sa[f"{feat}.mean"].double().numpy(), sb[f"{feat}.mean"].double().numpy()
        va, vb = sa[f"{feat}.std"].double().numpy() ** 2, sb[f"{feat}.std"].double().numpy() ** 2
        assert not np.allclose(ma, mb)  # the candidates' statistics really differ
        mean = alpha[0] * ma + alpha[1] * mb
        std = np.sqrt(alpha[0] * (va + ma ** 2) + alpha[1] * (vb + mb ** 2) - mean ** 2)
        np.testing.assert_allclose(norm[f"{feat}.mean"], mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(norm[f"{feat}.std"], std, rtol=1e-5, atol=1e-6)
    unnorm = got["stats"]["UnnormalizerProcessorStep"]
    np.testing.assert_allclose(unnorm["action.mean"], norm["action.mean"], rtol=1e-6)
    assert load_file(str(out / strategy / POST)).keys() == load_file(str(cands[0] / POST)).keys()


FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"  # shipped with the repo


@pytest.mark.skipif(not (FIXTURES / "act_tiny").is_dir(), reason="LeRobot fixtures not present")
def test_act_hook_reproduces_the_loss_lerobot_recorded(lerobot_python):
    got = run_side("hook_check.py", str(FIXTURES / "act_tiny"))
    assert got["hook"] == pytest.approx(got["lerobot"], rel=1e-6)  # LeRobot's own value, 0.8933...
    assert got["again"] == got["hook"] and got["with_grad"] == pytest.approx(got["hook"], rel=1e-7)
    assert got["tensors_with_grad"] > 30  # the loss is differentiable in (nearly) every weight
