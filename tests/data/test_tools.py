"""split / select / merge / with_columns keep every frame exactly and keep stats consistent."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chi0.data import (
    merge_datasets,
    open_dataset,
    select_episodes,
    split_dataset,
    with_columns,
    with_constant_columns,
)
from chi0.data.stats import aggregate_stats

from .conftest import LENGTHS


def _assert_same_episode(a, ea, b, eb):
    """Episode ea of a equals episode eb of b: every column (but the renumbered ones), image, video frame."""
    xa, xb = a.episode(ea), b.episode(eb)
    for k in xa:
        if k in ("episode_index", "index", "task_index"):
            continue
        np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)
    ga, gb = int(a.episode_from_index[ea]), int(b.episode_from_index[eb])
    for t in range(a.episode_lengths[ea]):
        assert a.task_of(ga + t) == b.task_of(gb + t)
    for k in a.video_keys:
        np.testing.assert_array_equal(a.video_frames(k, ea), b.video_frames(k, eb), err_msg=k)
    for k in a.image_keys:
        for t in range(a.episode_lengths[ea]):
            assert a.image_bytes(k, ga + t) == b.image_bytes(k, gb + t)


def test_split_is_a_disjoint_covering_partition(synthetic, tmp_path):
    src = open_dataset(synthetic)
    rec = split_dataset(synthetic, 2, seed=3, out_dir=tmp_path / "split", val_episodes=1)
    assert json.loads((tmp_path / "split" / "split.json").read_text())["subsets"] == rec["subsets"]
    groups = rec["subsets"] + [rec["val"]]
    flat = sorted(e for g in groups for e in g)
    assert flat == list(range(len(LENGTHS)))  # disjoint and covering
    assert len(rec["val"]) == 1 and all(len(g) >= 1 for g in rec["subsets"])
    for name, eps in [*zip(rec["subset_dirs"], rec["subsets"], strict=True), ("val", rec["val"])]:
        sub = open_dataset(tmp_path / "split" / name)
        assert sub.episode_lengths == [LENGTHS[e] for e in eps]
        for i, e in enumerate(eps):
            _assert_same_episode(src, e, sub, i)
            assert sub.episode_info(i)["success"] == src.episode_info(e)["success"]
        x = sub.columns()["observation.state"].astype(np.float64)
        np.testing.assert_allclose(sub.stats["observation.state"]["mean"], x.mean(0), rtol=1e-9)
        assert int(sub.stats["observation.state"]["count"][0]) == sub.num_frames
    # the same seed gives the same partition; another seed (usually) another
    again = split_dataset(synthetic, 2, seed=3, out_dir=tmp_path / "split2", val_episodes=1)
    assert again["subsets"] == rec["subsets"] and again["val"] == rec["val"]


def test_merge_of_split_restores_stats(synthetic, tmp_path):
    src = open_dataset(synthetic)
    rec = split_dataset(synthetic, 3, seed=0, out_dir=tmp_path / "s")
    parts = [tmp_path / "s" / d for d in rec["subset_dirs"]]
    merged = open_dataset(merge_datasets(parts, tmp_path / "m"))
    order = [e for g in rec["subsets"] for e in g]
    assert merged.episode_lengths == [LENGTHS[e] for e in order]
    for i, e in enumerate(order):
        _assert_same_episode(src, e, merged, i)
    for feat in ("observation.state", "action", "observation.images.top"):
        for stat in ("min", "max", "mean", "std", "count"):
            np.testing.assert_allclose(merged.stats[feat][stat], src.stats[feat][stat], rtol=1e-9, atol=1e-12)
    # stats.json is the aggregate of the per-episode stats
    agg = aggregate_stats(merged.episode_stats(e) for e in range(merged.num_episodes))
    np.testing.assert_allclose(agg["action"]["q50"], merged.stats["action"]["q50"])


def test_select_by_index_and_task(synthetic, tmp_path):
    src = open_dataset(synthetic)
    sel = open_dataset(select_episodes(synthetic, [3, 1], tmp_path / "a"))
    assert sel.episode_lengths == [LENGTHS[3], LENGTHS[1]] and sel.tasks == ["wipe", "place"]
    _assert_same_episode(src, 3, sel, 0)
    _assert_same_episode(src, 1, sel, 1)
    by_task = open_dataset(select_episodes(synthetic, out=tmp_path / "b", task="pick"))
    assert by_task.episode_lengths == [LENGTHS[0], LENGTHS[2]] and by_task.tasks == ["pick"]
    with pytest.raises(IndexError, match="out of range"):
        select_episodes(synthetic, [9], tmp_path / "c")
    with pytest.raises(ValueError, match="no task"):
        select_episodes(synthetic, out=tmp_path / "d", task="fly")
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


def test_v21_converts_to_v30_exactly(lerobot_fixtures, tmp_path):
    src = open_dataset(lerobot_fixtures / "v21_aloha_video")
    out = open_dataset(select_episodes(src, [2, 0, 1], tmp_path / "v30", format="v3.0"))  # default: v2.1 stays
    assert out.version == "v3.0"
    for i, e in enumerate([2, 0, 1]):
        _assert_same_episode(src, e, out, i)


def test_merge_rejects_different_features(synthetic, lerobot_fixtures, tmp_path):
    with pytest.raises(ValueError, match="fps|feature"):
        merge_datasets([synthetic, lerobot_fixtures / "v30_state_only"], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_with_columns_adds_values_and_rewrites_tasks(lerobot_fixtures, tmp_path):
    src = open_dataset(lerobot_fixtures / "v30_aloha_video")
    adv = [np.linspace(0, 1, n, dtype=np.float32) for n in src.episode_lengths]
    ind = [a > 0.5 for a in adv]
    out = open_dataset(with_columns(
        src, tmp_path / "adv",
        {"advantage": ({"dtype": "float32", "shape": [1], "names": None}, adv),
         "advantage_indicator": ({"dtype": "bool", "shape": [1], "names": None}, ind)},
        task_fn=lambda task, e, t: f"{task}, Advantage: {'positive' if ind[e][t] else 'negative'}"))
    for e in range(src.num_episodes):
        np.testing.assert_array_equal(out.episode(e)["advantage"], adv[e])
        np.testing.assert_array_equal(out.episode(e)["advantage_indicator"], ind[e])
        np.testing.assert_array_equal(out.episode(e)["observation.state"], src.episode(e)["observation.state"])
        np.testing.assert_array_equal(out.video_frames("observation.images.top", e),
                                      src.video_frames("observation.images.top", e))
    assert out.frame(0)["task"] == "transfer the cube, Advantage: negative"
    assert out.frame(39)["task"] == "transfer the cube, Advantage: positive"
    assert "advantage" in out.stats and float(out.stats["advantage"]["max"][0]) == 1.0
    with pytest.raises(ValueError, match="episode 1 has"):
        with_columns(src, tmp_path / "bad", {"x": ({"dtype": "float32", "shape": [1]}, [adv[0], adv[0], adv[2]])})
    assert not (tmp_path / "bad").exists()


def test_constant_columns_are_added_only_where_missing(synthetic, tmp_path):
    src = open_dataset(synthetic)
    out = with_constant_columns(synthetic, tmp_path / "tagged", {"intervention": 1, "operator_index": -1})
    ds = open_dataset(out)
    for e in range(ds.num_episodes):
        ep = ds.episode(e)
        assert np.all(ep["intervention"] == 1) and np.all(ep["operator_index"] == -1)
        assert len(ep["intervention"]) == src.episode_lengths[e]
    # nothing missing: the source itself, nothing written
    assert with_constant_columns(out, tmp_path / "again", {"intervention": 5}) == ds.root
    assert not (tmp_path / "again").exists()
