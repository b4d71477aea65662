"""Normalisation statistics: per episode (as LeRobot stores them) and aggregated over a dataset.

LeRobot keeps `min max mean std count q01 q10 q50 q90 q99` per feature and per episode, and
`meta/stats.json` aggregates them (pooled mean/variance, weighted-mean quantiles). chi0 does the same
when writing so split/merge outputs stay consistent with their sources, and `compute_stats` gives
exact dataset-wide quantiles for training normalisation.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from chi0.data.format import QUANTILES, STAT_NAMES, is_visual

if TYPE_CHECKING:
    from chi0.data.dataset import Dataset

Stats = dict[str, dict[str, np.ndarray]]

IMAGE_STAT_SIDE = 32  # images are strided down to about this many pixels per side before their stats


def downsample_image(image: np.ndarray) -> np.ndarray:
    """A strided view of a HWC image, about IMAGE_STAT_SIDE pixels per side (stats only)."""
    step = max(1, min(image.shape[0], image.shape[1]) // IMAGE_STAT_SIDE)
    return image[::step, ::step]


def feature_stats(values: np.ndarray, *, visual: bool = False) -> dict[str, np.ndarray]:
    """Stats of one feature over frames. values: [N, *shape]; visual: uint8 [N, H, W, C] -> per channel (C,1,1)
    on the 0..1 scale, as LeRobot stores image stats."""
    n = int(values.shape[0])
    if n == 0:
        raise ValueError("cannot compute statistics of zero frames")
    if visual:
        x = values.astype(np.float64) / 255.0
        c = x.shape[-1]
        flat = x.reshape(-1, c)  # pixels x channels
        keep = (c, 1, 1)
        out = {
            "min": flat.min(0).reshape(keep), "max": flat.max(0).reshape(keep),
            "mean": flat.mean(0).reshape(keep), "std": flat.std(0).reshape(keep),
            "count": np.array([n], dtype=np.int64),
        }
        qs = np.quantile(flat, list(QUANTILES.values()), axis=0)
        for (name, _), q in zip(QUANTILES.items(), qs, strict=True):
            out[name] = q.reshape(keep)
        return {k: out[k] for k in STAT_NAMES}
    x = values.reshape(n, -1) if values.ndim > 1 else values.reshape(n, 1)
    shape = values.shape[1:] if values.ndim > 1 else (1,)
    integer = np.issubdtype(x.dtype, np.integer) or x.dtype == np.bool_
    xf = x.astype(np.float64)
    mins, maxs = x.min(0), x.max(0)
    out = {
        "min": (mins.astype(np.int64) if integer else mins.astype(np.float64)).reshape(shape),
        "max": (maxs.astype(np.int64) if integer else maxs.astype(np.float64)).reshape(shape),
        "mean": xf.mean(0).reshape(shape), "std": xf.std(0).reshape(shape),
        "count": np.array([n], dtype=np.int64),
    }
    qs = np.quantile(xf, list(QUANTILES.values()), axis=0)
    for (name, _), q in zip(QUANTILES.items(), qs, strict=True):
        out[name] = q.reshape(shape)
    return {k: out[k] for k in STAT_NAMES}


def aggregate_stats(per_episode: Iterable[Stats]) -> Stats:
    """Combine per-episode stats the way LeRobot does: pooled mean and variance, weighted-mean quantiles."""
    episodes = list(per_episode)
    if not episodes:
        return {}
    keys: list[str] = []
    for ep in episodes:
        keys.extend(k for k in ep if k not in keys)
    out: Stats = {}
    for key in keys:
        items = [ep[key] for ep in episodes if key in ep]
        counts = np.array([float(np.asarray(s["count"]).reshape(-1)[0]) for s in items])
        total = counts.sum()
        w = counts / total
        means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in items])
        var = np.stack([np.asarray(s["std"], dtype=np.float64) ** 2 for s in items])
        bshape = (-1,) + (1,) * (means.ndim - 1)
        mean = (means * w.reshape(bshape)).sum(0)
        variance = ((var + (means - mean) ** 2) * w.reshape(bshape)).sum(0)
        agg: dict[str, np.ndarray] = {
            "min": np.min(np.stack([np.asarray(s["min"]) for s in items]), axis=0),
            "max": np.max(np.stack([np.asarray(s["max"]) for s in items]), axis=0),
            "mean": mean,
            "std": np.sqrt(np.maximum(variance, 0.0)),
            "count": np.array([int(total)], dtype=np.int64),
        }
        for name in QUANTILES:
            if all(name in s for s in items):
                qs = np.stack([np.asarray(s[name], dtype=np.float64) for s in items])
                agg[name] = (qs * w.reshape(bshape)).sum(0)
        out[key] = {k: agg[k] for k in STAT_NAMES if k in agg}
    return out


def compute_stats(source: Dataset | Mapping[str, np.ndarray], *, features: Iterable[str] | None = None,
                  image_frames: int = 500) -> Stats:
    """Exact dataset-wide stats {feature: {min,max,mean,std,count,q01,q10,q50,q90,q99}} (numpy).

    `source` is a Dataset (every non-visual feature over all frames; image/video features over up to
    `image_frames` evenly spread frames) or a mapping name -> [N, ...] array (uint8 [N,H,W,C] arrays
    are treated as images). Used for training normalisation, which wants true quantiles rather than
    LeRobot's weighted average of per-episode quantiles.
    """
    if isinstance(source, Mapping):
        names = list(features) if features is not None else list(source)
        return {n: feature_stats(np.asarray(source[n]),
                                 visual=np.asarray(source[n]).dtype == np.uint8 and np.asarray(source[n]).ndim == 4)
                for n in names}
    ds = source
    names = list(features) if features is not None else [k for k in ds.features if ds.features[k]["dtype"] != "string"]
    out: Stats = {}
    arrays = ds.columns()
    for name in names:
        spec = ds.features[name]
        if is_visual(spec):
            n = min(image_frames, ds.num_frames)
            idx = np.unique(np.linspace(0, ds.num_frames - 1, n).round().astype(int)) if n < ds.num_frames \
                else np.arange(ds.num_frames)
            imgs = np.stack([downsample_image(ds.image(name, int(i))) for i in idx])
            out[name] = feature_stats(imgs, visual=True)
            out[name]["count"] = np.array([ds.num_frames], dtype=np.int64)
        else:
            if name not in arrays:
                raise KeyError(f"{ds.root}: feature {name!r} has no data column")
            out[name] = feature_stats(arrays[name])
    return out


def stats_to_json(stats: Stats) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def stats_from_json(obj: Mapping[str, Mapping[str, Any]]) -> Stats:
    return {k: {s: np.asarray(v) for s, v in d.items()} for k, d in obj.items()}
