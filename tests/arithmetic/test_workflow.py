"""The whole pillar on a tiny synthetic dataset: split, train, merge under two validation sets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chi0.arithmetic.workflow import WorkflowConfig, run_model_arithmetic


def _make_dataset(root, episodes: int, offset: float):
    from chi0.data import create_dataset

    feats = {"observation.state": {"dtype": "float32", "shape": [4], "names": None},
             "action": {"dtype": "float32", "shape": [4], "names": None}}
    w = create_dataset(root, fps=10, features=feats)
    rng = np.random.default_rng(int(offset * 10))
    for _ in range(episodes):
        x = rng.normal(size=4).astype(np.float32) + offset
        for t in range(12):
            x = (x + 0.1 * np.sin(x + t)).astype(np.float32)
            w.add_frame({"observation.state": x, "action": (x + 0.05).astype(np.float32), "task": "reach"})
        w.save_episode()
    return w.finalize()


@pytest.mark.slow
def test_run_model_arithmetic_end_to_end(tmp_path):
    data = _make_dataset(tmp_path / "data", 6, 0.0)
    ood = _make_dataset(tmp_path / "ood", 2, 1.5)
    cfg = WorkflowConfig(n_subsets=2, val_episodes=2, strategies=["average", "greedy"],
                         batch_size=8, num_batches=2,
                         train_overrides={"steps": 4, "batch_size": 8, "log_every": 2, "val_every": 4,
                                          "plot": False, "val_batches": 1,
                                          "policy": {"dim": 16, "depth": 1, "heads": 2, "chunk_length": 4}})
    report = run_model_arithmetic(data, tmp_path / "ma", cfg, ood_val=ood)
    saved = json.loads((tmp_path / "ma" / "model_arithmetic_report.json").read_text())
    assert saved["job"] == "model_arithmetic"
    assert (tmp_path / "ma" / "model_arithmetic_report.png").stat().st_size > 1000
    assert sorted(report["validation"]) == ["in_domain", "ood"]
    split = saved["split"]
    assert len(split["subsets"]) == 2 and len(split["val"]) == 2
    assert not set(split["val"]) & set(split["subsets"][0] + split["subsets"][1])
    for name, ev in report["validation"].items():
        models = ev["models"]
        assert set(models) == {"single_best", "full_data", "average", "greedy"}
        assert models["single_best"]["loss"] == min(ev["candidate_losses"])
        assert models["greedy"]["loss"] <= models["single_best"]["loss"]
        other = "ood" if name == "in_domain" else "in_domain"
        assert all(isinstance(row[f"loss_on_{other}"], float) for row in models.values())
        assert (tmp_path / "ma" / "merges" / name / "greedy" / "model.safetensors").is_file()
