"""Train an advantage estimator of one variant on the pairs of a dataset.

Every variant gets the same budget: the same number of optimiser steps, batch size,
learning rate and encoder evaluations per step (the `value` variant regresses both
frames of each pair, so it sees as many observations as the pairwise variants).
Training runs through the shared trainer `chi0.train.fit` when it is installed; a plain
AdamW loop with the same schedule stands in otherwise (and for tiny test runs).
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chi0.advantage.model import VARIANTS, AdvantageEstimator, EstimatorConfig, save_estimator
from chi0.advantage.pairs import PairDataset, PairSampling, collate_pairs
from chi0.advantage.table import EpisodeTable, load_table
from chi0.train import TrainConfig, fit
from chi0.utils import get_logger, progress, summary_line, write_result
from chi0.utils.config import coerce

log = get_logger(__name__)


@dataclass(frozen=True)
class AdvantageTrainConfig:
    """Budget and shape of one estimator training run (defaults work on a laptop CPU)."""

    variant: str = "stage"
    steps: int = 2000
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    hidden_dim: int = 256
    depth: int = 3
    max_delta: int = 100
    p_any: float = 0.5
    camera_keys: tuple[str, ...] = ()
    image_size: tuple[int, int] = (64, 64)
    image_encoder: str = "cnn"  # "cnn" | "backbone" (pretrained, from backbone_path)
    backbone_path: str | None = None
    freeze_backbone: bool = True
    state_keys: tuple[str, ...] = ()
    progress_key: str | None = None
    use_shared_trainer: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        coerce(self, "camera_keys", tuple(self.camera_keys))
        coerce(self, "state_keys", tuple(self.state_keys))
        coerce(self, "image_size", tuple(self.image_size))


def build_estimator(table: EpisodeTable, cfg: AdvantageTrainConfig) -> AdvantageEstimator:
    """A fresh estimator sized for `table`, with its state normalisation set from the table."""
    ecfg = EstimatorConfig(variant=cfg.variant, state_dim=table.state_dim, num_stages=table.num_stages,
                           hidden_dim=cfg.hidden_dim, depth=cfg.depth, camera_keys=table.camera_keys,
                           image_size=cfg.image_size, state_keys=table.state_keys,
                           progress_key=table.progress_key, image_encoder=cfg.image_encoder,
                           backbone_path=cfg.backbone_path, freeze_backbone=cfg.freeze_backbone)
    torch.manual_seed(cfg.seed)
    model = AdvantageEstimator(ecfg)
    allstate = np.concatenate(table.state, axis=0)
    model.set_normalization(allstate.mean(axis=0), allstate.std(axis=0))
    return model


def _shared_config(TrainConfig: Any, cfg: AdvantageTrainConfig) -> Any:
    """The shared trainer's config with our budget (fields it lacks are skipped; `extra` overrides)."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    wanted = {"steps": cfg.steps, "batch_size": cfg.batch_size, "lr": cfg.lr, "weight_decay": cfg.weight_decay,
              "seed": cfg.seed, "num_workers": 0, "warmup_steps": max(1, min(100, cfg.steps // 10)),
              "min_lr_ratio": 0.0, "grad_clip": 1.0, "log_every": max(1, min(50, cfg.steps // 10))}
    wanted.update(cfg.extra)
    return TrainConfig(**{k: v for k, v in wanted.items() if k in names})


def plain_fit(model: AdvantageEstimator, data: PairDataset, cfg: AdvantageTrainConfig) -> dict[str, Any]:
    """AdamW with warm-up + cosine decay, gradient clipping at 1; what stands in for `chi0.train.fit`."""
    g = torch.Generator().manual_seed(cfg.seed)
    loader = torch.utils.data.DataLoader(data, batch_size=cfg.batch_size, shuffle=True, generator=g,
                                         drop_last=len(data) >= cfg.batch_size, collate_fn=collate_pairs)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warm = max(1, min(100, cfg.steps // 10))

    def lr_at(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1 + np.cos(np.pi * (step - warm) / max(1, cfg.steps - warm)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    model.train()
    losses: list[float] = []
    step = 0
    bar = progress(total=cfg.steps, desc=f"advantage[{cfg.variant}]", unit="step")
    while step < cfg.steps:
        for batch in loader:
            loss = model.compute_loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            step += 1
            bar.update(1)
            if step % 50 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4g}")
            if step >= cfg.steps:
                break
    bar.close()
    model.eval()
    return {"trainer": "plain", "final_loss": float(np.mean(losses[-50:])), "steps": step}


def fit_estimator(model: AdvantageEstimator, data: PairDataset, cfg: AdvantageTrainConfig,
                  out_dir: Path | None = None) -> dict[str, Any]:
    """Train `model` in place on `data`: the shared trainer `chi0.train.fit` when available and asked for.

    With the shared trainer, `out_dir` receives its log, loss curve and `train_result.json`
    beside the estimator files (it saves through `save_estimator`).
    """
    if not cfg.use_shared_trainer:
        return plain_fit(model, data, cfg)
    tcfg = _shared_config(TrainConfig, cfg)
    with tempfile.TemporaryDirectory(prefix="chi0-advantage-") as tmp:
        run_dir = out_dir if out_dir is not None else Path(tmp)
        result = fit(model, data, config=tcfg, out_dir=run_dir,
                     save_fn=lambda m, folder: save_estimator(m, folder), collate_fn=collate_pairs)
    model.eval()
    return {"trainer": "chi0.train.fit", "final_loss": float(result.final_loss), "steps": int(result.steps),
            "samples_per_s": float(result.samples_per_s)}


def train_estimator(data: EpisodeTable | str | os.PathLike[str], out_dir: str | os.PathLike[str],
                    config: AdvantageTrainConfig | None = None, *, episodes: list[int] | None = None,
                    write: bool = True) -> tuple[AdvantageEstimator, dict[str, Any]]:
    """Train one estimator; write it to `out_dir` (config.json, model.safetensors, result.json).

    `data` is an `EpisodeTable` or a LeRobot dataset root (loaded with `load_table`).
    """
    cfg = config or AdvantageTrainConfig()
    if isinstance(data, EpisodeTable):
        table = data if episodes is None else data.subset(episodes)
        source = "table"
    else:
        table = load_table(data, episodes=episodes, state_keys=cfg.state_keys or None,
                           camera_keys=cfg.camera_keys, image_size=cfg.image_size,
                           progress_key=cfg.progress_key, require_stages=cfg.variant == "stage")
        source = str(data)
    if cfg.variant == "stage" and table.stage_index is None:
        raise KeyError(f"{source}: the 'stage' variant needs a 'stage_index' column (chi0 advantage annotate)")
    out = Path(out_dir)
    model = build_estimator(table, cfg)
    pairs = PairDataset(table, cfg.variant, length=cfg.steps * cfg.batch_size,
                        sampling=PairSampling(cfg.max_delta, cfg.p_any, cfg.seed))
    t0 = time.perf_counter()
    info = fit_estimator(model, pairs, cfg, out if write else None)
    wall = time.perf_counter() - t0
    result = {"dataset": source, "variant": cfg.variant, "episodes": table.episode_index,
              "frames": int(sum(table.lengths)), "num_stages": table.num_stages,
              "progress_key": table.progress_key, "state_keys": list(table.state_keys),
              "camera_keys": list(table.camera_keys), "config": asdict(cfg), "train_wall_s": wall, **info}
    if write:
        save_estimator(model, out, training=result)
        write_result(out / "result.json", "advantage.train", result)
    log.info(summary_line("advantage.train", variant=cfg.variant, steps=cfg.steps,
                          loss=info.get("final_loss", float("nan")), wall_s=wall))
    return model, result
