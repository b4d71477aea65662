"""`fit`: the one training loop, for ANY `nn.Module` with `compute_loss(batch) -> Tensor`.

Hugging Face Accelerate places it on the CPU, one GPU or many processes
(`accelerate launch --num_processes N`), with optional bf16 autocast. AdamW, linear
warm-up then cosine decay, gradient clipping, optional EMA, periodic checkpoints,
resume, a held-out validation loss (fixed noise: the RNG is forked and seeded, so the
value is comparable between evaluations), a progress bar, a JSONL log and a loss-curve
PNG at the end.

Files in `out_dir`: the final checkpoint (whatever `save_fn` writes — for a
`FlowMatchingPolicy` `config.json`, `model.safetensors`, `stats.safetensors`),
`train_log.jsonl`, `loss_curve.png`, `train_result.json`, `training_state/` (resume) and
`checkpoints/step_XXXXXXX/` snapshots when `checkpoint_every > 0`.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from chi0.data import collate_batch
from chi0.policy.folder import (
    CONFIG_FILE,
    LOSS_CURVE_FILE,
    MODEL_FILE,
    TRAIN_LOG_FILE,
    TRAIN_RESULT_FILE,
    checkpoint_config,
    write_safetensors,
)
from chi0.train.config import TrainConfig
from chi0.train.state import has_training_state, load_training_state, save_training_state
from chi0.utils import (
    atomic_write_bytes,
    atomic_write_text,
    get_logger,
    progress,
    summary_line,
    write_json,
    write_result,
)

log = get_logger(__name__)

VAL_SEED_OFFSET = 12345  # validation noise/time come from torch.manual_seed(config.seed + this)

SaveFn = Callable[[nn.Module, Path], Any]


@dataclass
class FitResult:
    """What a training run produced; `model` holds the final (EMA, if enabled) weights."""

    out_dir: Path
    checkpoint: Path
    steps: int
    final_loss: float
    val_loss: float | None
    best_val_loss: float | None
    train_time_s: float
    samples_per_s: float
    log_path: Path
    plot_path: Path | None
    result_path: Path
    stopped_early: bool = False
    model: nn.Module | None = field(default=None, repr=False)


class _LossModule(nn.Module):
    """Routes forward() to compute_loss() so DDP's gradient hooks fire for any model."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Mapping[str, Any]) -> torch.Tensor:
        return self.model.compute_loss(batch)


def default_save(model: nn.Module, folder: Path) -> Any:
    """`model.save_checkpoint(folder)` when the model has one, else bare weights + a minimal config."""
    if hasattr(model, "save_checkpoint"):
        return model.save_checkpoint(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_safetensors(folder / MODEL_FILE, model.state_dict())
    write_json(folder / CONFIG_FILE, checkpoint_config(type(model).__name__))
    return folder


def effective_warmup(warmup: int, steps: int) -> int:
    """The warm-up actually used: `warmup`, unless it would take more than half of a short run (e.g. the
    default 100 steps in `chi0 train steps=50`, which would never reach the full learning rate); then
    a tenth of the run, with a warning saying so."""
    if warmup > 0 and warmup > steps / 2:
        scaled = max(1, steps // 10)
        log.warning("warm-up of %d steps is more than half of %d training steps; using %d (set warmup_steps "
                    "to choose)", warmup, steps, scaled)
        return scaled
    return warmup


def lr_lambda(step: int, *, warmup: int, total: int, min_ratio: float, time_frac: float = 0.0) -> float:
    """Linear warm-up to 1, then cosine decay to `min_ratio` at `total` steps — or earlier, when a time
    budget is `time_frac` spent further than the steps are (the schedule follows whichever ends first)."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress_frac = min(1.0, max((step - warmup) / span, time_frac))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress_frac))


def planned_steps(cfg: TrainConfig, n_items: int, batch_size: int, world: int = 1) -> int:
    """`cfg.steps`, or the steps that make `cfg.epochs` passes over `n_items` at this batch size."""
    if cfg.steps is not None:
        return int(cfg.steps)
    return max(1, math.ceil(cfg.epochs * n_items / max(1, batch_size * world)))


def describe_budget(cfg: TrainConfig, steps: int, n_items: int, batch_size: int, world: int = 1) -> str:
    """One line saying what the run will do and why, and a warning when it is under one pass of the data."""
    epochs = steps * batch_size * world / max(1, n_items)
    how = f"steps={cfg.steps}" if cfg.steps is not None else f"epochs={cfg.epochs:g}"
    line = (f"{steps} steps at batch {batch_size * world} = {epochs:.2f} epochs of {n_items} items ({how}"
            + (f", stopping by max_time_s={cfg.max_time_s:g}" if cfg.max_time_s is not None else "") + ")")
    return line


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list):
        return [_to_device(v, device) for v in batch]
    return batch


def _write_log(path: Path, records: list[dict[str, Any]]) -> None:
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in records))


def plot_losses(records: list[dict[str, Any]], path: Path) -> Path | None:
    """Train (and validation) loss against step on a log scale, written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    train = [(r["step"], r["loss"]) for r in records if r.get("loss") is not None]
    val = [(r["step"], r["val_loss"]) for r in records if r.get("val_loss") is not None]
    if not train and not val:
        return None
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if train:
        ax.plot(*zip(*train), label="train loss")
    if val:
        ax.plot(*zip(*val), "o-", label="validation loss")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if all(v > 0 for _, v in train + val):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


@torch.no_grad()
def evaluate(model: nn.Module, loader: DataLoader, *, batches: int, device: torch.device, seed: int,
             autocast: Callable[[], Any] | None = None) -> float:
    """Mean `compute_loss` over the first `batches` batches with a fixed RNG (noise, flow time)."""
    was_training = model.training
    model.eval()
    total, n = 0.0, 0
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        for i, batch in enumerate(loader):
            if i >= batches:
                break
            batch = _to_device(batch, device)
            if autocast is not None:
                with autocast():
                    loss = model.compute_loss(batch)
            else:
                loss = model.compute_loss(batch)
            total += float(loss.detach().float())
            n += 1
    model.train(was_training)
    return total / max(n, 1)


def _infinite(loader: DataLoader, start_epoch: int) -> Iterator[tuple[int, Any]]:
    epoch = start_epoch
    while True:
        if hasattr(loader, "set_epoch"):
            loader.set_epoch(epoch)
        n = 0
        for batch in loader:
            n += 1
            yield epoch, batch
        if n == 0:
            raise ValueError("training data yields no batches (is the dataset empty?)")
        epoch += 1


def make_accelerator(cfg: TrainConfig) -> Any:
    """A fresh `Accelerator` for this run's settings.

    Accelerate keeps its state process-wide, so a second `fit` in one process (the recipe
    trains several policies) with other precision/device settings would be refused; the
    per-run state is reset here, keeping the distributed process group of a launched job.
    """
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState, GradientState, PartialState

    if AcceleratorState._shared_state:
        single = PartialState._shared_state and PartialState().num_processes == 1
        AcceleratorState._reset_state(reset_partial_state=bool(single))
        GradientState._reset_state()
    # cpu=True also on machines without CUDA: only then does a launched job use gloo (MULTI_CPU)
    cpu = cfg.device == "cpu" or not torch.cuda.is_available()
    return Accelerator(cpu=cpu, mixed_precision=cfg.mixed_precision)


def fit(model: nn.Module, train_data: Dataset, *, config: TrainConfig | None = None,
        out_dir: str | os.PathLike[str], val_data: Dataset | None = None, save_fn: SaveFn | None = None,
        collate_fn: Callable[[list[Any]], Any] | None = None,
        extra_result: dict[str, Any] | None = None) -> FitResult:
    """Train `model` (anything with `compute_loss(batch) -> scalar Tensor`) on `train_data`.

    Works unchanged under `accelerate launch`: every process runs this, data is sharded,
    gradients are averaged, and only the main process writes files.
    """
    from accelerate.utils import set_seed

    cfg = config or TrainConfig()
    if not hasattr(model, "compute_loss"):
        raise TypeError(f"fit: {type(model).__name__} has no compute_loss(batch) method")
    out = Path(out_dir)
    save = save_fn or default_save
    accelerator = make_accelerator(cfg)
    set_seed(cfg.seed)
    main = accelerator.is_main_process
    if main:
        out.mkdir(parents=True, exist_ok=True)

    n_train = len(train_data)  # type: ignore[arg-type]
    if n_train == 0:
        raise ValueError("fit: train_data is empty")
    world = accelerator.num_processes
    bs = min(cfg.batch_size, max(1, n_train // world))
    collate_fn = collate_fn or collate_batch  # torch's default collate, passing through batches built whole
    loader = DataLoader(train_data, batch_size=bs, shuffle=True, drop_last=n_train >= bs * world,
                        num_workers=cfg.num_workers, collate_fn=collate_fn,
                        persistent_workers=cfg.num_workers > 0)
    val_loader = None
    if val_data is not None and len(val_data) > 0:  # type: ignore[arg-type]
        val_loader = DataLoader(val_data, batch_size=cfg.batch_size, shuffle=False, num_workers=0,
                                collate_fn=collate_fn)

    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                   {"params": no_decay, "weight_decay": 0.0}],
                                  lr=cfg.lr, betas=tuple(cfg.betas))
    total = planned_steps(cfg, n_train, bs, world)
    budget = describe_budget(cfg, total, n_train, bs, world)
    epochs_planned = total * bs * world / n_train
    if epochs_planned < 1.0:
        log.warning("training budget is less than one pass over the data: %s; most items are never seen "
                    "(raise steps or epochs)", budget)
    elif main:
        log.info("train: %s", budget)
    warmup = effective_warmup(cfg.warmup_steps, total)
    clock = {"frac": 0.0}  # share of max_time_s spent, read by the schedule
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_lambda(s, warmup=warmup, total=total, min_ratio=cfg.min_lr_ratio,
                                       time_frac=clock["frac"]))

    wrapper = _LossModule(model)
    wrapper, optimizer, loader = accelerator.prepare(wrapper, optimizer, loader)
    core: nn.Module = accelerator.unwrap_model(wrapper).model
    ema = None
    if cfg.ema_decay is not None:
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        ema = AveragedModel(core, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)

    records: list[dict[str, Any]] = []
    step, epoch = 0, 0
    if cfg.resume and has_training_state(out):
        meta = load_training_state(out, model=core, optimizer=optimizer, scheduler=scheduler, ema=ema)
        step, epoch = int(meta["step"]), int(meta["epoch"])
        records = [r for r in meta.get("log", []) if r.get("step", 0) <= step]
        log.info("resumed from %s at step %d", out / "training_state", step)
    log_path, plot_path, result_path = out / TRAIN_LOG_FILE, out / LOSS_CURVE_FILE, out / TRAIN_RESULT_FILE

    def saved_model() -> nn.Module:
        return ema.module if ema is not None else core  # type: ignore[return-value]

    def validate() -> float | None:
        if val_loader is None:
            return None
        return evaluate(saved_model(), val_loader, batches=cfg.val_batches, device=accelerator.device,
                        seed=cfg.seed + VAL_SEED_OFFSET, autocast=accelerator.autocast)

    def checkpoint(final: bool) -> None:
        accelerator.wait_for_everyone()
        if main:
            save_training_state(out, model=core, optimizer=optimizer, scheduler=scheduler, step=step,
                                epoch=epoch, ema=ema, log=records)
            if final:
                save(saved_model(), out)
            else:
                snap = out / "checkpoints" / f"step_{step:07d}"
                save(saved_model(), snap)
                snaps = sorted((out / "checkpoints").glob("step_*"))
                for old in snaps[: max(0, len(snaps) - max(1, cfg.keep_checkpoints))]:
                    shutil.rmtree(old, ignore_errors=True)
        accelerator.wait_for_everyone()

    bar = progress(total=total, desc="train", unit="step", initial=step) if main else None
    wrapper.train()
    t_run = time.perf_counter()
    # a resumed run has already spent the time of its last record (what a time budget counts)
    t_start = t_run - float(records[-1].get("time_s", 0.0) if records else 0.0)
    start_step, samples, last_loss = step, 0, float("nan")
    best_val: float | None = min((r["val_loss"] for r in records if r.get("val_loss") is not None),
                                 default=None)
    last_val: float | None = None
    stopped_early = False
    window: list[float] = []
    data = _infinite(loader, epoch)
    while step < total:
        if cfg.max_time_s is not None:
            clock["frac"] = (time.perf_counter() - t_start) / cfg.max_time_s
        epoch, batch = next(data)
        loss = wrapper(batch)
        accelerator.backward(loss)
        grad_norm = accelerator.clip_grad_norm_(wrapper.parameters(), cfg.grad_clip) if cfg.grad_clip > 0 else None
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        if ema is not None:
            ema.update_parameters(core)
        step += 1
        samples += bs * world
        window.append(float(loss.detach().float()))
        if bar is not None:
            bar.update(1)
        out_of_time = cfg.max_time_s is not None and step < total and \
            time.perf_counter() - t_start > cfg.max_time_s
        is_log = step % max(1, cfg.log_every) == 0 or step == total or out_of_time
        is_val = val_loader is not None and (step % max(1, cfg.val_every) == 0 or step == total)
        if is_log or is_val:
            mean_loss = torch.tensor(sum(window) / len(window), device=accelerator.device)
            last_loss = float(accelerator.reduce(mean_loss, reduction="mean"))
            window.clear()
            elapsed = time.perf_counter() - t_start
            rec: dict[str, Any] = {"step": step, "epoch": epoch, "loss": last_loss,
                                   "lr": float(scheduler.get_last_lr()[0]),
                                   "grad_norm": None if grad_norm is None else float(grad_norm),
                                   "samples_per_s": samples / max(time.perf_counter() - t_run, 1e-9),
                                   "time_s": elapsed}
            if is_val:
                last_val = validate()
                rec["val_loss"] = last_val
                if last_val is not None and (best_val is None or last_val < best_val):
                    best_val = last_val
            records.append(rec)
            if main:
                _write_log(log_path, records)
                if bar is not None:
                    bar.set_postfix(loss=f"{last_loss:.4f}", **({"val": f"{last_val:.4f}"} if is_val else {}))
            if cfg.max_time_s is not None and step < total:
                over = torch.tensor(float(elapsed > cfg.max_time_s), device=accelerator.device)
                if float(accelerator.reduce(over, reduction="sum")) > 0:
                    stopped_early = True
        if cfg.checkpoint_every > 0 and step % cfg.checkpoint_every == 0 and step < total:
            checkpoint(final=False)
        if stopped_early:
            log.info("max_time_s=%.0f reached at step %d; stopping", cfg.max_time_s, step)
            break
    if bar is not None:
        bar.close()
    train_time = time.perf_counter() - t_start  # a resumed run's time includes what it had spent before
    if val_loader is not None and (not records or records[-1].get("step") != step or "val_loss" not in records[-1]):
        last_val = validate()
        if last_val is not None and (best_val is None or last_val < best_val):
            best_val = last_val
        records.append({"step": step, "epoch": epoch, "loss": last_loss, "val_loss": last_val})
    checkpoint(final=True)
    sps = (step - start_step) * bs * world / max(time.perf_counter() - t_run, 1e-9)
    plot = None
    if main:
        _write_log(log_path, records)
        if cfg.plot:
            plot = plot_losses(records, plot_path)
        figures = {"steps": step, "planned_steps": total, "epochs": step * bs * world / n_train,
                   "final_loss": last_loss, "val_loss": last_val, "best_val_loss": best_val,
                   "train_time_s": train_time, "samples_per_s": sps, "processes": world,
                   "threads": torch.get_num_threads(), "device": str(accelerator.device),
                   "stopped_early": stopped_early,
                   "stop_reason": "max_time_s" if stopped_early else "steps"}
        write_result(result_path, "train", {**figures, "out_dir": out, "config": _jsonable_config(cfg),
                                            **(extra_result or {})})
        log.info(summary_line("train", **{k: v for k, v in figures.items() if v is not None}))
    accelerator.wait_for_everyone()
    if ema is not None:
        core.load_state_dict(ema.module.state_dict())  # type: ignore[attr-defined]
    accelerator.free_memory()
    return FitResult(out_dir=out, checkpoint=out, steps=step, final_loss=last_loss, val_loss=last_val,
                     best_val_loss=best_val, train_time_s=train_time, samples_per_s=sps, log_path=log_path,
                     plot_path=plot, result_path=result_path, stopped_early=stopped_early, model=core)


def _jsonable_config(cfg: TrainConfig) -> dict[str, Any]:
    try:
        return cfg.to_json()
    except Exception:  # a config subclass with exotic fields must not break the result file
        return {"repr": repr(cfg)}
