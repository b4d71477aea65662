"""Training state for resume, without pickle: tensors in safetensors, the rest in JSON.

`training_state/` holds `model.safetensors` (the raw, non-EMA weights), `ema.safetensors`
(when EMA is on), `optimizer.safetensors` (AdamW moments flattened to
`state/<param index>/<name>`), `rng.safetensors` (torch CPU/CUDA generator states) and
`state.json` (step, epoch, optimizer param groups, scheduler state, log so far).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from chi0.policy.folder import MODEL_FILE, read_safetensors, write_safetensors
from chi0.utils import atomic_dir, read_json, write_json

STATE_DIR = "training_state"


def _optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    sd = opt.state_dict()
    flat = {f"state/{idx}/{name}": (v if isinstance(v, torch.Tensor) else torch.tensor(v))
            for idx, per in sd["state"].items() for name, v in per.items()}
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return flat, groups


def _optimizer_from_flat(flat: dict[str, torch.Tensor], groups: list[dict[str, Any]]) -> dict[str, Any]:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in flat.items():
        _, idx, name = key.split("/", 2)
        state.setdefault(int(idx), {})[name] = v
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    return {"state": state, "param_groups": groups}


def save_training_state(out_dir: str | os.PathLike[str], *, model: torch.nn.Module,
                        optimizer: torch.optim.Optimizer, scheduler: Any, step: int, epoch: int,
                        ema: torch.nn.Module | None, log: list[dict[str, Any]]) -> Path:
    folder = Path(out_dir) / STATE_DIR
    with atomic_dir(folder, overwrite=True) as tmp:
        write_safetensors(tmp / MODEL_FILE, model.state_dict())
        if ema is not None:
            write_safetensors(tmp / "ema.safetensors", ema.state_dict())
        flat, groups = _optimizer_to_flat(optimizer)
        write_safetensors(tmp / "optimizer.safetensors", flat)
        rng = {"torch_cpu": torch.get_rng_state()}
        if torch.cuda.is_available():
            for i, s in enumerate(torch.cuda.get_rng_state_all()):
                rng[f"torch_cuda_{i}"] = s
        write_safetensors(tmp / "rng.safetensors", rng)
        write_json(tmp / "state.json", {"step": step, "epoch": epoch, "param_groups": groups,
                                        "scheduler": scheduler.state_dict(), "log": log})
    return folder


def has_training_state(out_dir: str | os.PathLike[str]) -> bool:
    return (Path(out_dir) / STATE_DIR / "state.json").is_file()


def load_training_state(out_dir: str | os.PathLike[str], *, model: torch.nn.Module,
                        optimizer: torch.optim.Optimizer, scheduler: Any,
                        ema: torch.nn.Module | None) -> dict[str, Any]:
    """Restore everything saved by `save_training_state`; returns state.json (step, epoch, log)."""
    folder = Path(out_dir) / STATE_DIR
    meta = read_json(folder / "state.json")
    state = read_safetensors(folder / MODEL_FILE)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{folder / 'model.safetensors'}: does not match the model being trained ({exc})") from None
    if ema is not None:
        ema_path = folder / "ema.safetensors"
        if ema_path.is_file():
            ema.load_state_dict(read_safetensors(ema_path), strict=True)
        else:  # EMA switched on at resume: start it from the current weights
            ema.module.load_state_dict(model.state_dict())  # type: ignore[attr-defined]
    optimizer.load_state_dict(_optimizer_from_flat(read_safetensors(folder / "optimizer.safetensors"),
                                                   meta["param_groups"]))
    scheduler.load_state_dict(meta["scheduler"])
    rng = read_safetensors(folder / "rng.safetensors")
    torch.set_rng_state(rng["torch_cpu"])
    if torch.cuda.is_available():
        states = [rng[k] for k in sorted(rng) if k.startswith("torch_cuda_")]
        if len(states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states)
    return meta
