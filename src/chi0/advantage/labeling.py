"""Per-frame advantage, the binary indicator, and the labelled dataset.

For frame t the advantage is the estimator's A(oₜ → oₜ₊Δ | gₜ) with Δ = `interval`
(the chunk length, 50). Near the end of an episode, where t+Δ runs past the last frame,
the reference uses the remaining span Δ' = T−1−t and rescales by Δ/Δ'; we do the same and
clip to [−1, 1]. The last frame (Δ' = 0) repeats the previous frame's value.

The indicator marks the top ε fraction (by default 30%) positive: exactly round(ε·n)
frames, over the whole dataset or within each stage (`per_stage`), ties broken by frame
order. Policies are conditioned on it through the task prompt
"<task>, Advantage: positive|negative", as openpi-style prompt conditioning does.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chi0.advantage.model import AdvantageEstimator, load_estimator
from chi0.advantage.table import EpisodeTable, load_table
from chi0.data import open_dataset, with_columns
from chi0.data.tools import check_destination
from chi0.keys import INDICATOR_KEY, with_indicator
from chi0.utils import get_logger, progress, summary_line, write_result

log = get_logger(__name__)


def advantage_prompt(task: str, positive: bool) -> str:
    """"<task>, Advantage: positive|negative" (an existing suffix is replaced, not stacked)."""
    return with_indicator(task, "positive" if positive else "negative")


def check_top(top: float) -> float:
    if not 0.0 < float(top) < 1.0:
        raise ValueError(f"--top must lie strictly between 0 and 1, got {top}")
    return float(top)


def end_spans(length: int, interval: int) -> tuple[np.ndarray, np.ndarray]:
    """For each frame t: the partner frame min(t+Δ, T−1) and the rescale factor Δ/Δ' (0 where Δ' = 0)."""
    if interval < 1:
        raise ValueError(f"interval must be >= 1, got {interval}")
    t = np.arange(length)
    partner = np.minimum(t + interval, length - 1)
    span = partner - t
    scale = np.where(span > 0, interval / np.maximum(span, 1), 0.0)
    return partner, scale


def _finish(raw: np.ndarray, scale: np.ndarray) -> np.ndarray:
    out = np.clip(raw * scale, -1.0, 1.0).astype(np.float32)
    zero = np.flatnonzero(scale == 0)
    for i in zero:  # only the last frame: repeat the previous value
        out[i] = out[i - 1] if i > 0 else 0.0
    return out


def progress_advantage(progress: np.ndarray, interval: int, target_scale: float = 1.0) -> np.ndarray:
    """The ground-truth counterpart of the per-frame advantage: scale·(P[t+Δ] − P[t]) with the same end rule."""
    progress = np.asarray(progress, dtype=np.float64)
    partner, scale = end_spans(progress.shape[0], interval)
    return _finish(target_scale * (progress[partner] - progress), scale)


def _obs(table: EpisodeTable, ep: int, frames: np.ndarray, device: torch.device) -> dict[str, torch.Tensor]:
    obs = {"state": torch.from_numpy(table.state[ep][frames]).to(device)}
    if table.images:
        for cam, arr in table.images[ep].items():
            obs[f"images.{cam}"] = torch.from_numpy(np.ascontiguousarray(arr[frames])).to(device)
    return obs


@torch.no_grad()
def compute_advantages(model: AdvantageEstimator, table: EpisodeTable, *, interval: int = 50,
                       batch_size: int = 1024, device: str | torch.device | None = None,
                       show_progress: bool = True) -> list[np.ndarray]:
    """Per-frame advantage (float32 [T] per episode, variant units, in [−1, 1]), batched across frames.

    Runs on `device`, by default wherever the model's weights are.
    """
    device = torch.device(device) if device is not None else next(model.parameters()).device
    model = model.to(device).eval()
    if model.config.camera_keys and tuple(model.config.camera_keys) != table.camera_keys:
        raise KeyError(f"estimator expects cameras {model.config.camera_keys}, data has {table.camera_keys}")
    if table.state_dim != model.config.state_dim:
        raise ValueError(f"estimator expects state dim {model.config.state_dim} "
                         f"({model.config.state_keys}), data has {table.state_dim} ({table.state_keys})")
    if model.variant == "stage" and table.stage_index is None:
        raise KeyError("the 'stage' estimator needs a 'stage_index' column in the data")
    s = model.config.num_stages
    out = []
    bar = progress(total=int(sum(table.lengths)), desc="advantage", unit="frame") if show_progress else None
    for ep in range(table.num_episodes):
        n = table.lengths[ep]
        partner, scale = end_spans(n, interval)
        stages = table.stages(ep)
        raw = np.zeros(n, dtype=np.float64)
        for lo in range(0, n, batch_size):
            idx = np.arange(lo, min(n, lo + batch_size))
            g = torch.from_numpy(stages[idx] / s).float().to(device)
            a = model.advantage(_obs(table, ep, idx, device), _obs(table, ep, partner[idx], device), g)
            raw[idx] = a.cpu().numpy()
            if bar is not None:
                bar.update(len(idx))
        out.append(_finish(raw, scale))
    if bar is not None:
        bar.close()
    return out


def top_fraction_indicator(values: Sequence[np.ndarray], top: float = 0.3,
                           groups: Sequence[np.ndarray] | None = None) -> list[np.ndarray]:
    """Mark exactly round(top·n) frames positive: the largest values, per group when `groups` is given.

    `values` and `groups` are per-episode arrays; ties are broken by position (earlier frame
    first), so the count is exact even when many values are equal.
    """
    top = check_top(top)
    lengths = [len(v) for v in values]
    flat = np.concatenate([np.asarray(v, dtype=np.float64).reshape(-1) for v in values]) if values else np.zeros(0)
    keys = (np.concatenate([np.asarray(g).reshape(-1) for g in groups]) if groups is not None
            else np.zeros(flat.shape[0], dtype=np.int64))
    if keys.shape[0] != flat.shape[0]:
        raise ValueError(f"groups cover {keys.shape[0]} frames but values cover {flat.shape[0]}")
    flags = np.zeros(flat.shape[0], dtype=bool)
    for key in np.unique(keys):
        where = np.flatnonzero(keys == key)
        k = round(top * where.size)
        if k == 0:
            continue
        order = np.lexsort((where, -flat[where]))  # value descending, then index ascending
        flags[where[order[:k]]] = True
    return np.split(flags, np.cumsum(lengths)[:-1]) if lengths else []


def threshold_of(values: Sequence[np.ndarray], flags: Sequence[np.ndarray]) -> float:
    """The smallest positive value (the effective threshold ε-quantile), NaN if none is positive."""
    v = np.concatenate(values)
    f = np.concatenate(flags)
    return float(v[f].min()) if f.any() else float("nan")


def label_table(model: AdvantageEstimator, table: EpisodeTable, *, interval: int = 50, top: float = 0.3,
                per_stage: bool = False, batch_size: int = 1024,
                device: str | torch.device | None = None) -> tuple[list[np.ndarray], list[np.ndarray], dict[str, Any]]:
    """(advantage per episode, indicator per episode, figures incl. throughput) for an in-memory table."""
    check_top(top)
    if per_stage and table.stage_index is None:
        raise KeyError("--per-stage needs a 'stage_index' column in the dataset (chi0 advantage annotate)")
    t0 = time.perf_counter()
    adv = compute_advantages(model, table, interval=interval, batch_size=batch_size, device=device)
    wall = time.perf_counter() - t0
    flags = top_fraction_indicator(adv, top, groups=table.stage_index if per_stage else None)
    frames = int(sum(table.lengths))
    figures = {"frames": frames, "episodes": table.num_episodes, "interval": interval, "top": top,
               "per_stage": per_stage, "positive_fraction": float(np.concatenate(flags).mean()) if frames else 0.0,
               "threshold": threshold_of(adv, flags), "inference_s": wall,
               "frames_per_s": frames / wall if wall > 0 else float("inf")}
    return adv, flags, figures


def label_dataset(root: str | os.PathLike[str], estimator: str | os.PathLike[str] | AdvantageEstimator,
                  out: str | os.PathLike[str] | None = None, *, interval: int = 50, top: float = 0.3,
                  per_stage: bool = False, in_place: bool = False, overwrite: bool = False,
                  batch_size: int = 1024, device: str = "cpu", format: str | None = None) -> dict[str, Any]:
    """Write `advantage` (float32) and `advantage_indicator` (bool) columns and the prompt variants.

    The labelled dataset keeps the source's LeRobot version (a v2.1 dataset comes back v2.1, with the
    prompts "<task>, Advantage: positive|negative" in meta/tasks.jsonl, where kai0/openpi training reads
    them) unless `format` ("v3.0" or "v2.1") asks for the other.

    The labelled dataset is a new folder `out`, built completely before it appears (the data
    layer's `with_columns`); with `in_place` the source folder is replaced by the labelled one
    only once that is complete.
    """
    check_top(top)
    root = Path(root)
    check_destination(out, in_place)
    model = estimator if isinstance(estimator, AdvantageEstimator) else load_estimator(estimator, device)
    ds = open_dataset(root)
    if per_stage and "stage_index" not in ds.features:
        raise KeyError(f"{root}: --per-stage needs a 'stage_index' column (annotate it first: chi0 advantage annotate)")
    cfg = model.config
    table = load_table(ds, state_keys=cfg.state_keys, camera_keys=cfg.camera_keys,
                       image_size=cfg.image_size if cfg.camera_keys else None,
                       progress_key=None, num_stages=cfg.num_stages if "stage_index" in ds.features else None)
    t0 = time.perf_counter()
    adv, flags, figures = label_table(model, table, interval=interval, top=top, per_stage=per_stage,
                                      batch_size=batch_size, device=device)
    columns = {
        "advantage": ({"dtype": "float32", "shape": [1], "names": None}, adv),
        INDICATOR_KEY: ({"dtype": "bool", "shape": [1], "names": None}, flags),
    }

    def task_fn(task: str, episode_index: int, frame_index: int) -> str:
        return advantage_prompt(task, bool(flags[episode_index][frame_index]))

    written = with_columns(root, out, columns, task_fn=task_fn, in_place=in_place, overwrite=overwrite,
                           format=format)
    result = {"dataset": str(root), "out": str(written), "estimator": str(estimator) if not isinstance(
        estimator, AdvantageEstimator) else "in-memory", "variant": cfg.variant, **figures,
        "wall_s": time.perf_counter() - t0}
    write_result(written / "meta" / "chi0_advantage_labels.json", "advantage.label", result)
    log.info(summary_line("advantage.label", frames=figures["frames"], positive=figures["positive_fraction"],
                          frames_per_s=figures["frames_per_s"]))
    return result
