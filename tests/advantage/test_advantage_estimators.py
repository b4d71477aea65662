"""Each estimator variant recovers a known progress function; checkpoints round-trip without pickle."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from chi0.advantage import (
    AdvantageTrainConfig,
    compute_advantages,
    evaluate_estimator,
    load_estimator,
    synthetic_episodes,
    train_estimator,
)
from chi0.advantage.model import AdvantageEstimator, EstimatorConfig
from chi0.advantage.pairs import PairDataset, PairSampling

BUDGET = {"steps": 300, "batch_size": 64, "hidden_dim": 64, "lr": 2e-3, "extra": {"plot": False}}


@pytest.fixture(scope="module")
def data():
    train, _ = synthetic_episodes(12, num_stages=3, seed=0)
    held, _ = synthetic_episodes(4, num_stages=3, seed=1)
    return train, held


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    train, _ = data
    out = {}
    for variant in ("stage", "direct", "value"):
        folder = tmp_path_factory.mktemp(variant)
        model, result = train_estimator(train, folder, AdvantageTrainConfig(variant=variant, **BUDGET))
        out[variant] = (model, folder, result)
    return out


def _pair_batch(table, n: int, seed: int) -> dict[str, torch.Tensor]:
    data = PairDataset(table, "direct", length=n, sampling=PairSampling(max_delta=100, p_any=0.5, seed=seed))
    return torch.utils.data.default_collate([data[i] for i in range(n)])


@pytest.mark.parametrize("variant", ["stage", "direct", "value"])
def test_variant_recovers_known_progress_on_held_out_episodes(trained, data, variant: str) -> None:
    model, _, result = trained[variant]
    _, held = data
    assert result["trainer"] == "chi0.train.fit"
    batch = _pair_batch(held, 600, seed=7)
    obs_a = {"state": batch["obs_a.state"]}
    obs_b = {"state": batch["obs_b.state"]}
    with torch.no_grad():
        pred = model.advantage(obs_a, obs_b, batch["stage"]).numpy()
    truth = (batch["progress_b"] - batch["progress_a"]).numpy()
    if variant == "stage":
        truth = np.clip(3 * truth, -1, 1)
    assert np.corrcoef(pred, truth)[0, 1] > 0.9
    assert np.all(np.abs(pred) <= 1.0)
    figures = evaluate_estimator(model, held, interval=50, top=0.3)
    assert figures["progress_spearman"] > 0.95
    assert figures["indicator_agreement"] > 0.6


def test_value_head_tracks_progress(trained, data) -> None:
    model, _, _ = trained["value"]
    _, held = data
    with torch.no_grad():
        v = model.value({"state": torch.from_numpy(np.concatenate(held.state))}).numpy()
    assert np.corrcoef(v, np.concatenate(held.progress))[0, 1] > 0.95


def test_checkpoint_round_trip_is_exact_and_pickle_free(trained, data) -> None:
    model, folder, _ = trained["stage"]
    _, held = data
    files = {p.name for p in Path(folder).iterdir()}
    assert {"config.json", "model.safetensors", "result.json"} <= files
    meta = json.loads((Path(folder) / "config.json").read_text())
    assert meta["chi0_advantage_estimator"] == 1 and meta["config"]["variant"] == "stage"
    assert meta["config"]["num_stages"] == 3
    loaded = load_estimator(folder)
    a = compute_advantages(model.cpu(), held, interval=50, show_progress=False)
    b = compute_advantages(loaded, held, interval=50, show_progress=False)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
        assert x.dtype == np.float32 and np.all(np.abs(x) <= 1)


def test_stage_is_an_explicit_input() -> None:
    torch.manual_seed(0)
    model = AdvantageEstimator(EstimatorConfig(variant="stage", state_dim=4, num_stages=3, hidden_dim=16))
    obs = {"state": torch.randn(5, 4)}
    out0 = model.pair(obs, obs, torch.zeros(5))
    out1 = model.pair(obs, obs, torch.full((5,), 2 / 3))
    assert not torch.allclose(out0, out1)
    with pytest.raises(ValueError, match="needs the stage"):
        model.pair(obs, obs, None)
    value = AdvantageEstimator(EstimatorConfig(variant="value", state_dim=4, hidden_dim=16))
    with pytest.raises(ValueError, match="no pairwise head"):
        value.pair(obs, obs)


def test_bad_config_and_missing_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="variant must be one of"):
        EstimatorConfig(variant="recap")
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_estimator(tmp_path)
    (tmp_path / "config.json").write_text('{"chi0_checkpoint": 1}')
    with pytest.raises(ValueError, match="not a chi0 advantage estimator"):
        load_estimator(tmp_path)


def test_unknown_config_keys_are_refused_by_name(trained, tmp_path: Path) -> None:
    """An estimator's config.json with a key no EstimatorConfig field has (a newer chi0's, a typo) is an error
    naming the key, not silently dropped; every key an estimator was ever saved with is still a field."""
    model, folder, _ = trained["stage"]
    meta = json.loads((Path(folder) / "config.json").read_text())
    copy = tmp_path / "est"
    shutil.copytree(folder, copy)
    meta["config"]["hidden_width"] = 64
    (copy / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"config\.json: config: EstimatorConfig: unknown field\(s\) \['hidden_width'\]"):
        load_estimator(copy)
    del meta["config"]["hidden_width"]
    (copy / "config.json").write_text(json.dumps(meta))
    loaded = load_estimator(copy)
    assert loaded.config == model.config and isinstance(loaded.config.image_size, tuple)  # JSON lists -> tuples


def test_image_encoder_path_trains_and_labels() -> None:
    train, _ = synthetic_episodes(3, num_stages=2, min_stage_len=10, max_stage_len=15, seed=2)
    rng = np.random.default_rng(0)
    train.images = [{"observation.images.top": rng.integers(0, 255, size=(n, 16, 16, 3), dtype=np.uint8)}
                    for n in train.lengths]
    model, _ = train_estimator(train, "unused", AdvantageTrainConfig(variant="direct", steps=3, batch_size=8,
                                                                    hidden_dim=16, image_size=(16, 16),
                                                                    use_shared_trainer=False), write=False)
    assert model.config.camera_keys == ("observation.images.top",)
    adv = compute_advantages(model, train, interval=5, show_progress=False)
    assert [a.shape[0] for a in adv] == train.lengths


def test_compare_estimators_writes_table_and_keeps_held_out_apart(tmp_path: Path) -> None:
    from chi0.advantage import compare_estimators
    from chi0.advantage.evaluate import evaluate_many

    table, _ = synthetic_episodes(6, num_stages=2, min_stage_len=15, max_stage_len=25, seed=4)
    cfg = AdvantageTrainConfig(steps=15, batch_size=16, hidden_dim=16, use_shared_trainer=False)
    res = compare_estimators(table, out_dir=tmp_path, seeds=(0, 1), config=cfg, heldout_episodes=[4, 5],
                             interval=10, max_plots=1)
    assert set(res["rows"]) == {"stage", "direct", "value", "ground_truth"}
    assert res["heldout_episodes"] == [4, 5]
    for variant in ("stage", "direct", "value"):
        assert res["rows"][variant]["seeds"] == 2 and len(res["runs"][variant]) == 2
        trained_on = json.loads((tmp_path / variant / "seed1" / "result.json").read_text())["episodes"]
        assert trained_on == [0, 1, 2, 3]
    assert res["rows"]["ground_truth"]["sfr"]["mean"] == 1.0
    md = (tmp_path / "comparison.md").read_text()
    assert md.count("\n| ") >= 5 and "ground_truth" in md
    assert len(list((tmp_path / "plots").glob("*.png"))) == 3
    with pytest.raises(ValueError, match="both training and held-out"):
        compare_estimators(table, out_dir=tmp_path / "x", config=cfg, train_episodes=[0, 4], heldout_episodes=[4])
    ev = evaluate_many(table.subset([4, 5]), [tmp_path / v / f"seed{s}" for v in ("stage", "value") for s in (0, 1)],
                       tmp_path / "ev", interval=10, group=True)
    assert set(ev["rows"]) == {"stage", "value", "ground_truth"} and ev["rows"]["stage"]["seeds"] == 2
