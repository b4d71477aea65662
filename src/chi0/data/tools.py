"""Episode tools: split (Model Arithmetic's disjoint subsets), select, merge, and add columns.

All of them copy episodes into new datasets with `DatasetWriter.add_episode_from`, in the source's
own version (v3.0 or v2.1) unless `format` asks for the other: numeric
columns and PNG images are copied value for value and video packets are moved without re-encoding,
so every frame is preserved exactly. Episodes are renumbered 0..N-1 in the output; the statistics are
rebuilt from the (unchanged) per-episode statistics, so they stay consistent with the sources.
Outputs appear atomically: an interrupted run leaves nothing under the final name.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from chi0.data.create import create_dataset
from chi0.data.dataset import Dataset, EpisodeIndexError, open_dataset
from chi0.data.format import DEFAULT_FEATURES, is_video, output_version
from chi0.data.writer import DatasetWriter
from chi0.utils import atomic_dir, progress, write_json

PathLike = str | os.PathLike[str]


def _as_dataset(src: Dataset | PathLike) -> Dataset:
    return src if isinstance(src, Dataset) else open_dataset(src)


def _user_features(ds: Dataset) -> dict[str, dict[str, Any]]:
    return {k: v for k, v in ds.features.items() if k not in DEFAULT_FEATURES}


def _codec(ds: Dataset) -> str:
    for k in ds.video_keys:
        return str(ds.features[k].get("info", {}).get("video.codec", "av1"))
    return "av1"


def _writer_for(ds: Dataset, out: PathLike, features: dict[str, dict[str, Any]] | None = None,
                overwrite: bool = False, format: str | None = None) -> DatasetWriter:
    feats = features if features is not None else _user_features(ds)
    opts = {k: ds.info[k] for k in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb") if k in ds.info}
    return create_dataset(out, ds.fps, feats, robot_type=ds.robot_type, video_codec=_codec(ds), overwrite=overwrite,
                          codebase_version=output_version(format, ds.version), **opts)


def copy_episodes(sources: Sequence[tuple[Dataset, Sequence[int]]], out: PathLike, *, overwrite: bool = False,
                  features: dict[str, dict[str, Any]] | None = None, columns: Any = None,
                  task_fn: Callable[[str, int, int], str] | None = None, desc: str = "copy",
                  format: str | None = None) -> Path:
    """Write the given (dataset, episodes) in order into a new dataset at `out`, in the first source's
    version unless `format` ("v3.0" or "v2.1") says otherwise."""
    first = sources[0][0]
    writer = _writer_for(first, out, features, overwrite, format)
    try:
        total = sum(len(eps) for _, eps in sources)
        bar = progress(total=total, desc=desc, unit="ep")
        for ds, eps in sources:
            for e in eps:
                cols = columns(ds, e) if columns is not None else None
                writer.add_episode_from(ds, int(e), columns=cols, task_fn=task_fn)
                bar.update(1)
        bar.close()
        return writer.finalize()
    except BaseException:
        writer.abort()
        raise


def _check_episodes(ds: Dataset, episodes: Sequence[int]) -> list[int]:
    out = []
    for e in episodes:
        if not 0 <= int(e) < ds.num_episodes:
            raise EpisodeIndexError(f"{ds.root}: episode index {e} out of range (dataset has {ds.num_episodes})")
        out.append(int(e))
    if len(set(out)) != len(out):
        raise ValueError(f"{ds.root}: episode list has duplicates: {out}")
    return out


def split_dataset(root: Dataset | PathLike, n_subsets: int, seed: int, out_dir: PathLike, val_episodes: int = 0,
                  *, overwrite: bool = False, format: str | None = None) -> dict[str, Any]:
    """Randomly partition episodes into `n_subsets` disjoint datasets (plus an optional validation set).

    Writes `out_dir/subset_<i>/` (sizes differ by at most one episode), `out_dir/val/` when
    `val_episodes > 0`, and `out_dir/split.json` with the source episode indices of each. Returns that record.
    """
    ds = _as_dataset(root)
    n_subsets = int(n_subsets)
    if n_subsets < 1:
        raise ValueError(f"n_subsets must be >= 1, got {n_subsets}")
    if not 0 <= val_episodes < ds.num_episodes:
        raise ValueError(f"{ds.root}: val_episodes must be in [0, {ds.num_episodes - 1}], got {val_episodes}")
    if ds.num_episodes - val_episodes < n_subsets:
        raise ValueError(f"{ds.root}: {ds.num_episodes - val_episodes} episodes cannot fill {n_subsets} subsets")
    perm = np.random.default_rng(seed).permutation(ds.num_episodes)
    val = sorted(int(e) for e in perm[:val_episodes])
    rest = perm[val_episodes:]
    subsets = [sorted(int(e) for e in part) for part in np.array_split(rest, n_subsets)]
    record: dict[str, Any] = {"source": str(ds.root), "seed": int(seed), "n_subsets": n_subsets,
                              "subsets": subsets, "val": val, "subset_dirs": [f"subset_{i}" for i in range(n_subsets)],
                              "val_dir": "val" if val else None}
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for i, eps in enumerate(subsets):
            copy_episodes([(ds, eps)], tmp / f"subset_{i}", desc=f"subset {i}", format=format)
        if val:
            copy_episodes([(ds, val)], tmp / "val", desc="val", format=format)
        write_json(tmp / "split.json", record)
    return record


def select_episodes(root: Dataset | PathLike, episodes: Sequence[int] | None = None, out: PathLike | None = None,
                    *, task: str | None = None, overwrite: bool = False, format: str | None = None) -> Path:
    """A new dataset with the given episodes (in the given order) or every episode whose tasks include `task`."""
    if out is None:
        raise ValueError("select_episodes needs an output path `out`")
    ds = _as_dataset(root)
    if (episodes is None) == (task is None):
        raise ValueError("select_episodes: give exactly one of `episodes` or `task`")
    if task is not None:
        if task not in ds.tasks:
            raise ValueError(f"{ds.root}: no task {task!r} (tasks: {ds.tasks})")
        episodes = [e for e in range(ds.num_episodes) if task in ds.episode_info(e)["tasks"]]
    eps = _check_episodes(ds, episodes or [])
    if not eps:
        raise ValueError(f"{ds.root}: selection is empty")
    return copy_episodes([(ds, eps)], out, overwrite=overwrite, desc="select", format=format)


def _feature_signature(spec: dict[str, Any]) -> tuple[Any, ...]:
    return spec["dtype"], tuple(spec["shape"])


def merge_datasets(roots: Sequence[Dataset | PathLike], out: PathLike, *, overwrite: bool = False,
                   format: str | None = None) -> Path:
    """Concatenate datasets with equal fps and features (dtype and shape) into one new dataset (in the
    first one's version unless `format` says otherwise)."""
    datasets = [_as_dataset(r) for r in roots]
    if not datasets:
        raise ValueError("merge_datasets: no input datasets")
    base = datasets[0]
    feats = _user_features(base)
    for ds in datasets[1:]:
        if ds.fps != base.fps:
            raise ValueError(f"{ds.root}: fps {ds.fps} differs from {base.root} ({base.fps})")
        other = _user_features(ds)
        for k in sorted(set(feats) | set(other)):
            a, b = feats.get(k), other.get(k)
            if a is None or b is None or _feature_signature(a) != _feature_signature(b):
                raise ValueError(f"{ds.root}: feature {k!r} is {b and _feature_signature(b)}, "
                                 f"{base.root} has {a and _feature_signature(a)}; merge needs equal features")
    return copy_episodes([(ds, list(range(ds.num_episodes))) for ds in datasets], out, overwrite=overwrite,
                         desc="merge", format=format)


def check_destination(out_root: PathLike | None, in_place: bool) -> None:
    """A job that writes a dataset either to a new folder or in place, never both or neither."""
    if in_place == (out_root is not None):
        raise ValueError("give exactly one of --out DATASET2 or --in-place")


def with_columns(src_root: Dataset | PathLike, out_root: PathLike | None,
                 columns: dict[str, tuple[dict[str, Any], Sequence[np.ndarray]]], *,
                 task_fn: Callable[[str, int, int], str] | None = None, overwrite: bool = False,
                 in_place: bool = False, format: str | None = None) -> Path:
    """A new dataset equal to the source plus extra/replaced per-frame columns, in the source's version
    unless `format` ("v3.0" or "v2.1") says otherwise.

    `columns`: name -> (feature spec {"dtype", "shape", "names"}, one [T, ...] array per episode).
    `task_fn(task, episode_index, frame_index) -> str` rewrites each frame's task (e.g. appending
    ", Advantage: positive"). Stats are recomputed; videos are copied, not re-encoded. `out_root` may equal
    the source when `overwrite=True`; `in_place=True` (with `out_root=None`) replaces the source. Either way
    the new dataset replaces the old one only once complete.
    """
    if in_place:
        check_destination(out_root, in_place)
        out_root, overwrite = _as_dataset(src_root).root, True
    elif out_root is None:
        check_destination(out_root, in_place)
    ds = _as_dataset(src_root)
    feats = _user_features(ds)
    for name, (spec, per_episode) in columns.items():
        if is_video(spec) or spec.get("dtype") == "image":
            raise ValueError(f"with_columns: column {name!r} must be numeric, not {spec.get('dtype')}")
        if name in DEFAULT_FEATURES:
            raise ValueError(f"with_columns: {name!r} is a bookkeeping column and cannot be replaced")
        if len(per_episode) != ds.num_episodes:
            raise ValueError(f"with_columns: column {name!r} has {len(per_episode)} episode arrays, "
                             f"{ds.root} has {ds.num_episodes} episodes")
        for e, arr in enumerate(per_episode):
            if len(arr) != ds.episode_lengths[e]:
                raise ValueError(f"with_columns: column {name!r} episode {e} has {len(arr)} values, "
                                 f"the episode has {ds.episode_lengths[e]} frames")
        feats[name] = {"dtype": spec["dtype"], "shape": list(spec["shape"]), "names": spec.get("names")}

    def cols(_: Dataset, e: int) -> dict[str, np.ndarray]:
        return {name: np.asarray(per_episode[e]) for name, (_, per_episode) in columns.items()}

    same = Path(out_root).resolve() == ds.root.resolve()
    if same and not overwrite:
        raise FileExistsError(f"{out_root}: is the source dataset (pass overwrite=True to replace it)")
    return copy_episodes([(ds, list(range(ds.num_episodes)))], out_root, overwrite=overwrite, features=feats,
                         columns=cols, task_fn=task_fn, desc="with_columns", format=format)


def with_constant_columns(root: PathLike, out: PathLike, values: dict[str, int]) -> Path:
    """`root` plus a constant per-frame int64 column for each of `values` it lacks, written to `out`; `root`
    itself when it lacks none, `out` as it is when a dataset is already there (resumable callers). Per-frame
    tags (`intervention`, `operator_index`) must be present on both sides of a `merge_datasets`."""
    out = Path(out)
    if (out / "meta" / "info.json").is_file():
        return out
    ds = _as_dataset(root)
    missing = {k: v for k, v in values.items() if k not in ds.features}
    if not missing:
        return ds.root
    cols = {k: ({"dtype": "int64", "shape": [1], "names": None},
                [np.full(n, v, dtype=np.int64) for n in ds.episode_lengths]) for k, v in missing.items()}
    return Path(with_columns(ds, out, cols, overwrite=True))


__all__ = ["check_destination", "copy_episodes", "merge_datasets", "select_episodes", "split_dataset", "with_columns",
           "with_constant_columns"]
