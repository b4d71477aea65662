"""Normalisation statistics of a merge are the α-mixture's statistics, in every layout users bring."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from chi0.arithmetic import merge_checkpoints, merge_naive
from chi0.arithmetic.stats_mix import mix_flat_stats, mix_stat_group, split_stat_key
from chi0.data.stats import feature_stats

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"  # shipped with the repo
PRE = "policy_preprocessor_step_3_normalizer_processor.safetensors"
POST = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"


def _samples(seed: int, n: int, loc: float, scale: float) -> np.ndarray:
    return np.random.default_rng(seed).normal(loc, scale, size=(n, 3))


def test_mixture_of_sample_stats_is_the_stats_of_the_pooled_samples():
    a, b = _samples(0, 4000, 0.0, 1.0), _samples(1, 6000, 3.0, 0.5)
    sa, sb = feature_stats(a), feature_stats(b)
    alpha = [0.4, 0.6]  # the pooled data's own proportions
    mixed = mix_stat_group([sa, sb], alpha)
    pooled = feature_stats(np.concatenate([a, b]))
    np.testing.assert_allclose(mixed["mean"], pooled["mean"], rtol=1e-10)
    np.testing.assert_allclose(mixed["std"], pooled["std"], rtol=1e-10)  # not 0.4·σa + 0.6·σb
    assert not np.allclose(mixed["std"], 0.4 * sa["std"] + 0.6 * sb["std"], rtol=0.05)
    np.testing.assert_array_equal(mixed["min"], pooled["min"])
    np.testing.assert_array_equal(mixed["max"], pooled["max"])
    assert int(np.round(mixed["count"][0])) == 0.4 * 4000 + 0.6 * 6000
    # quantiles from the mixture CDF of piecewise-linear candidate CDFs: close to the pooled sample quantiles
    # (within the error of linear interpolation between stored quantiles), and far closer than averaging them
    for q in ("q10", "q50", "q90"):
        np.testing.assert_allclose(mixed[q], pooled[q], atol=0.2)
        averaged = 0.4 * sa[q] + 0.6 * sb[q]
        assert np.all(np.abs(mixed[q] - pooled[q]) < 0.5 * np.abs(averaged - pooled[q]))
    assert np.all(np.diff(np.stack([mixed[q] for q in ("q01", "q10", "q50", "q90", "q99")]), axis=0) > 0)


def test_one_hot_and_identical_statistics_are_exact():
    s = [{"mean": np.array([1.0, 2.0]), "std": np.array([0.1, 0.3]), "q01": np.array([0.5, 1.0]),
          "q99": np.array([1.5, 3.0])}, {"mean": np.array([5.0, 2.0]), "std": np.array([2.0, 0.3]),
                                         "q01": np.array([0.0, 1.0]), "q99": np.array([9.0, 3.0])}]
    one_hot = mix_stat_group(s, [0.0, 1.0])
    assert all(np.array_equal(one_hot[k], s[1][k]) for k in s[1])
    same = mix_stat_group([s[0], s[0]], [0.3, 0.7])
    assert all(np.array_equal(same[k], s[0][k]) for k in s[0])


def test_stat_keys_of_every_layout_are_grouped_by_feature():
    assert split_stat_key("observation.state/mean") == ("observation.state", "mean")  # chi0
    assert split_stat_key("observation.images.top.q99") == ("observation.images.top", "q99")  # LeRobot
    assert split_stat_key("@stats/pre.safetensors/action.std") == ("@stats/pre.safetensors/action", "std")
    assert split_stat_key("something_else") == ("something_else", "")
    flat = [{"x.mean": torch.tensor([0.0]), "x.std": torch.tensor([1.0]), "x.count": torch.tensor([10])},
            {"x.mean": torch.tensor([2.0]), "x.std": torch.tensor([1.0]), "x.count": torch.tensor([30])}]
    out = mix_flat_stats(flat, [0.5, 0.5])
    assert out["x.mean"].item() == 1.0 and out["x.std"].item() == pytest.approx(np.sqrt(2.0))
    assert out["x.count"].dtype == torch.int64 and out["x.count"].item() == 20


def _lerobot_candidate(dst: Path, src: str, shift: float, spread: float) -> Path:
    """A copy of a LeRobot-written ACT fixture whose normaliser statistics describe other data."""
    shutil.copytree(FIXTURES / src, dst)
    for name in (PRE, POST):
        st = load_file(str(dst / name))
        for k in list(st):
            if k.endswith(".mean"):
                st[k] = st[k] + shift
            elif k.endswith(".std"):
                st[k] = st[k] * spread
            elif k.endswith((".min", ".max", ".q01", ".q10", ".q50", ".q90", ".q99")):
                st[k] = st[k] * spread + shift
            elif k.endswith(".count"):
                st[k] = st[k] * (2 if spread > 1 else 1)
        save_file(st, str(dst / name))
    return dst


@pytest.mark.skipif(not (FIXTURES / "act_tiny").is_dir(), reason="LeRobot fixtures not present")
def test_lerobot_processor_stats_are_mixed_as_a_mixture(tmp_path):
    a = _lerobot_candidate(tmp_path / "a", "act_tiny", 0.0, 1.0)
    b = _lerobot_candidate(tmp_path / "b", "act_tiny_b", 50.0, 3.0)
    alpha = [0.25, 0.75]
    res = merge_checkpoints([a, b], alpha, tmp_path / "m")
    assert res.format == "lerobot"
    for name in (PRE, POST):
        sa, sb, sm = (load_file(str(p / name)) for p in (a, b, tmp_path / "m"))
        assert sa["action.count"].dtype == sm["action.count"].dtype
        for feat in ("action", "observation.state") if name == PRE else ("action",):
            ma, mb = sa[f"{feat}.mean"].double(), sb[f"{feat}.mean"].double()
            va, vb = sa[f"{feat}.std"].double() ** 2, sb[f"{feat}.std"].double() ** 2
            mean = 0.25 * ma + 0.75 * mb
            std = torch.sqrt(0.25 * (va + ma ** 2) + 0.75 * (vb + mb ** 2) - mean ** 2)
            torch.testing.assert_close(sm[f"{feat}.mean"].double(), mean, rtol=1e-6, atol=1e-5)
            torch.testing.assert_close(sm[f"{feat}.std"].double(), std, rtol=1e-6, atol=1e-5)
            assert torch.equal(sm[f"{feat}.min"], torch.minimum(sa[f"{feat}.min"], sb[f"{feat}.min"]))
            assert torch.equal(sm[f"{feat}.max"], torch.maximum(sa[f"{feat}.max"], sb[f"{feat}.max"]))
            lo = torch.minimum(sa[f"{feat}.q50"], sb[f"{feat}.q50"])
            hi = torch.maximum(sa[f"{feat}.q50"], sb[f"{feat}.q50"])
            assert torch.all(sm[f"{feat}.q50"] >= lo - 1e-4) and torch.all(sm[f"{feat}.q50"] <= hi + 1e-4)
    # the in-memory naive merge (the benchmark baseline) writes the same statistics
    merge_naive([a, b], alpha, tmp_path / "naive")
    for name in (PRE, POST):
        sm, sn = load_file(str(tmp_path / "m" / name)), load_file(str(tmp_path / "naive" / name))
        assert all(torch.equal(sm[k], sn[k]) for k in sm)


def _openpi_candidate(root: Path, seed: int, shift: float) -> Path:
    g = torch.Generator().manual_seed(seed)
    root.mkdir()
    save_file({"w": torch.randn(4, 4, generator=g)}, str(root / "model.safetensors"))
    stats = {"state": {"mean": [shift, 1.0], "std": [1.0, 2.0], "q01": [shift - 2.3, -3.7], "q99": [shift + 2.3, 5.7]},
             "actions": {"mean": [0.0], "std": [0.5 + shift], "q01": [-1.0], "q99": [1.0]}}
    (root / "assets" / "trossen").mkdir(parents=True)
    (root / "assets" / "trossen" / "norm_stats.json").write_text(json.dumps({"norm_stats": stats}))
    return root


def test_openpi_norm_stats_json_is_mixed(tmp_path):
    a, b = _openpi_candidate(tmp_path / "a", 0, 0.0), _openpi_candidate(tmp_path / "b", 1, 4.0)
    res = merge_checkpoints([a, b], [0.5, 0.5], tmp_path / "m")
    assert res.mixed_files == ["assets/trossen/norm_stats.json"]
    ns = json.loads((tmp_path / "m" / "assets" / "trossen" / "norm_stats.json").read_text())["norm_stats"]
    assert ns["state"]["mean"] == pytest.approx([2.0, 1.0])
    assert ns["state"]["std"][0] == pytest.approx(np.sqrt(1.0 + 4.0))  # σ² + spread of the means
    assert ns["state"]["std"][1] == pytest.approx(2.0)  # identical in both: unchanged
    assert ns["actions"]["std"] == pytest.approx([np.sqrt(0.5 * 0.25 + 0.5 * 4.5 ** 2)])
    # quantiles of the mixture: the 1% point of an even mixture of two well-separated bumps lies in the
    # lower bump, below its own 2% point and above its 0%-ish tail
    assert -2.3 - 0.5 < ns["state"]["q01"][0] < -2.3 + 1.0
    assert 4 + 2.3 - 1.0 < ns["state"]["q99"][0] < 4 + 2.3 + 0.5
    # a candidate without the file: a clear error naming it, and nothing written
    (b / "assets" / "trossen" / "norm_stats.json").unlink()
    with pytest.raises(FileNotFoundError, match="norm_stats.json"):
        merge_checkpoints([a, b], [0.5, 0.5], tmp_path / "m2")
    assert not (tmp_path / "m2").exists()
