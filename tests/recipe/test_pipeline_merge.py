"""The recipe merges operator demos (with `operator_index`) and DAgger data (with `intervention`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from chi0.data import create_dataset, open_dataset
from chi0.recipe.pipeline import NO_OPERATOR, merge_aligned


def _dataset(root: Path, extra: dict[str, int], lengths: tuple[int, ...]) -> Path:
    feats = {"observation.state": {"dtype": "float32", "shape": [2], "names": None},
             "action": {"dtype": "float32", "shape": [2], "names": None},
             **{k: {"dtype": "int64", "shape": [1], "names": None} for k in extra}}
    w = create_dataset(root, fps=10, features=feats)
    for n in lengths:
        for t in range(n):
            w.add_frame({"observation.state": np.full(2, t, np.float32), "action": np.zeros(2, np.float32),
                         "task": "t", **{k: np.array([v], np.int64) for k, v in extra.items()}})
        w.save_episode()
    return Path(w.finalize())


def _column(root: Path, key: str) -> np.ndarray:
    return np.asarray(open_dataset(root).columns()[key]).reshape(-1)


def test_demos_from_operators_merge_with_dagger_data(tmp_path: Path) -> None:
    demos = _dataset(tmp_path / "demos", {"operator_index": 2, "intervention": 1}, (3, 4))
    dagger = _dataset(tmp_path / "dagger", {"intervention": 0}, (5,))
    out = merge_aligned([demos, dagger], tmp_path / "merged", tmp_path)
    ds = open_dataset(out)
    assert ds.num_episodes == 3 and ds.num_frames == 12
    assert _column(out, "operator_index").tolist() == [2] * 7 + [NO_OPERATOR] * 5
    assert _column(out, "intervention").tolist() == [1] * 7 + [0] * 5
    assert "operator_index" not in open_dataset(dagger).features  # the inputs are left as they were
