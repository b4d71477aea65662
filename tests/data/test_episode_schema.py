"""Appending episodes with other info fields keeps every meta/episodes file on one schema (LeRobot needs it)."""

from __future__ import annotations

import hashlib

import pyarrow.parquet as pq

from chi0.data import open_dataset
from chi0.data.augment import TimeScaleConfig, time_scale_dataset


def _digest(root):
    return {p.relative_to(root): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_time_scale_merge_unifies_episode_metadata_and_leaves_the_source_alone(image_dataset, tmp_path):
    before = _digest(image_dataset)
    out = tmp_path / "ts"
    time_scale_dataset(image_dataset, out, config=TimeScaleConfig(factor=2, ratio=1.0, merge=True))
    files = sorted((out / "meta" / "episodes").rglob("*.parquet"))
    assert len(files) >= 2  # originals' file (hard-linked at first) + the appended copies' file
    schemas = [pq.read_schema(f).remove_metadata() for f in files]
    assert all(s.equals(schemas[0]) for s in schemas[1:])
    assert {"time_scale_factor", "success"} <= set(schemas[0].names)
    ds = open_dataset(out)
    assert ds.num_episodes == 6 and ds.episode_info(0).get("time_scale_factor") is None
    assert ds.episode_info(3)["time_scale_factor"] == 2 and ds.episode_info(0)["success"] is True
    assert _digest(image_dataset) == before  # the appended dataset's hard-linked files were not written through
