"""Stage columns and advantage labels round-trip through the LeRobot dataset format; the CLI drives it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from chi0.advantage import (
    AdvantageTrainConfig,
    annotate_dataset,
    label_dataset,
    synthetic_episodes,
    train_estimator,
)
from chi0.advantage.stages import episode_stage_columns
from chi0.data import create_dataset, open_dataset

TASK = "stack the blocks"


@pytest.fixture(scope="module")
def raw_dataset(tmp_path_factory) -> tuple[Path, list[list[int]]]:
    table, bounds = synthetic_episodes(4, num_stages=3, min_stage_len=12, max_stage_len=25, state_dim=6, seed=5)
    root = tmp_path_factory.mktemp("adv") / "raw"
    feats = {"observation.state": {"dtype": "float32", "shape": [6], "names": None},
             "action": {"dtype": "float32", "shape": [6], "names": None}}
    w = create_dataset(root, fps=10, features=feats)
    for states in table.state:
        for s in states:
            w.add_frame({"observation.state": s, "action": s, "task": TASK})
        w.save_episode()
    w.finalize()
    return root, bounds


@pytest.fixture(scope="module")
def annotated(raw_dataset, tmp_path_factory) -> Path:
    root, bounds = raw_dataset
    f = tmp_path_factory.mktemp("b") / "bounds.csv"
    f.write_text("episode_index,b1,b2\n" + "".join(f"{e},{b[0]},{b[1]}\n" for e, b in enumerate(bounds)))
    out = root.parent / "annotated"
    res = annotate_dataset(root, f, out)
    assert res["num_stages"] == 3
    return out


def test_stage_columns_round_trip(annotated, raw_dataset) -> None:
    _, bounds = raw_dataset
    ds = open_dataset(annotated)
    assert ds.features["stage_index"]["dtype"] == "int64"
    assert ds.features["stage_progress_gt"]["shape"] == [1]
    for e in range(ds.num_episodes):
        ep = ds.episode(e)
        want = episode_stage_columns(ds.episode_lengths[e], bounds[e], 3)
        np.testing.assert_array_equal(ep["stage_index"], want["stage_index"])
        np.testing.assert_allclose(ep["stage_progress_gt"], want["stage_progress_gt"], atol=1e-6)
        np.testing.assert_allclose(ep["progress_gt"], want["progress_gt"], atol=1e-6)
    note = json.loads((annotated / "meta" / "chi0_stage_annotation.json").read_text())
    assert note["num_stages"] == 3


def test_labels_round_trip_per_stage(annotated, tmp_path: Path) -> None:
    train_estimator(annotated, tmp_path / "est", AdvantageTrainConfig(
        variant="stage", steps=20, batch_size=32, hidden_dim=32, use_shared_trainer=False))
    out = tmp_path / "labelled"
    res = label_dataset(annotated, tmp_path / "est", out, interval=10, top=0.3, per_stage=True)
    assert res["frames_per_s"] > 0
    ds = open_dataset(out)
    assert ds.features["advantage"]["dtype"] == "float32"
    assert ds.features["advantage_indicator"]["dtype"] == "bool"
    adv = np.concatenate([ds.episode(e)["advantage"] for e in range(ds.num_episodes)])
    ind = np.concatenate([ds.episode(e)["advantage_indicator"] for e in range(ds.num_episodes)])
    stage = np.concatenate([ds.episode(e)["stage_index"] for e in range(ds.num_episodes)])
    assert adv.dtype == np.float32 and ind.dtype == np.bool_
    for k in range(3):
        assert ind[stage == k].sum() == round(0.3 * (stage == k).sum())
    for i in range(ds.num_frames):
        want = f"{TASK}, Advantage: {'positive' if ind[i] else 'negative'}"
        assert ds.task_of(i) == want
    assert sorted(ds.tasks) == sorted({f"{TASK}, Advantage: positive", f"{TASK}, Advantage: negative"})


def test_label_in_place_and_bad_inputs(annotated, raw_dataset, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(annotated, copy)
    train_estimator(annotated, tmp_path / "est", AdvantageTrainConfig(
        variant="direct", steps=5, batch_size=16, hidden_dim=16, use_shared_trainer=False))
    label_dataset(copy, tmp_path / "est", None, interval=10, top=0.5, in_place=True)
    ds = open_dataset(copy)
    assert "advantage_indicator" in ds.features and "stage_index" in ds.features
    assert np.concatenate([ds.episode(e)["advantage_indicator"] for e in range(4)]).mean() == pytest.approx(
        0.5, abs=1 / ds.num_frames)
    raw, _ = raw_dataset
    with pytest.raises(KeyError, match="--per-stage needs a 'stage_index' column"):
        label_dataset(raw, tmp_path / "est", tmp_path / "x", per_stage=True)
    with pytest.raises(ValueError, match="--top must lie strictly between 0 and 1, got 1.5"):
        label_dataset(annotated, tmp_path / "est", tmp_path / "y", top=1.5)
    with pytest.raises(ValueError, match="exactly one of --out"):
        label_dataset(annotated, tmp_path / "est", None)
    with pytest.raises(KeyError, match="has no 'stage_index' column"):
        train_estimator(raw, tmp_path / "e2", AdvantageTrainConfig(variant="stage", steps=1))


def test_cli_annotate_train_label_evaluate(raw_dataset, tmp_path: Path, capsys) -> None:
    from chi0.cli.main import main

    root, bounds = raw_dataset
    f = tmp_path / "bounds.json"
    fps = 10
    f.write_text(json.dumps({"unit": "seconds", "episodes": {str(e): [b[0] / fps, b[1] / fps]
                                                             for e, b in enumerate(bounds)}}))
    ann = tmp_path / "ann"
    assert main(["advantage", "annotate", str(root), "--boundaries", str(f), "--out", str(ann)]) == 0
    est = tmp_path / "est"
    assert main(["advantage", "train", str(ann), "--variant", "value", "--out", str(est), "--steps", "10",
                 "--batch-size", "16", "--hidden-dim", "16", "--episodes", "0:3", "--plain-loop"]) == 0
    lab = tmp_path / "lab"
    assert main(["advantage", "label", str(ann), "--estimator", str(est), "--interval", "10", "--top", "0.3",
                 "--out", str(lab)]) == 0
    assert "advantage_indicator" in open_dataset(lab).features
    ev = tmp_path / "ev"
    assert main(["advantage", "evaluate", str(ann), "--estimator", str(est), "--episodes", "3",
                 "--interval", "10", "--out", str(ev), "--plots", "1"]) == 0
    result = json.loads((ev / "evaluation.json").read_text())
    assert result["episodes"] == [3]
    assert "ground_truth" in result["rows"]
    assert list((ev / "plots").glob("*.png"))
    assert "MSTD" in (ev / "evaluation.md").read_text()
    bad = tmp_path / "bad.csv"
    bad.write_text("episode_index,b1,b2\n0,5,400\n")
    assert main(["advantage", "annotate", str(root), "--boundaries", str(bad), "--out", str(tmp_path / "z")]) == 1
    assert "episode 0: boundary 400 is outside the episode" in capsys.readouterr().err
