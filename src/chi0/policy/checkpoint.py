"""Policy checkpoint folders (layout: `chi0.policy.folder`): `config.json`, `model.safetensors`
(or shards + index), `stats.safetensors`.

No pickle anywhere: tensors go to safetensors, metadata to JSON, each file written
atomically; `config.json` is written last so its presence marks a complete checkpoint.
Normalisation stats are stored flat as `<feature>/<stat>` float32 tensors, so Model
Arithmetic can mix them with the same weights as the parameters.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chi0.policy.config import POLICY_TYPE, PolicyConfig
from chi0.policy.folder import (
    CHECKPOINT_TAG,
    CHECKPOINT_VERSION,
    CONFIG_FILE,
    MODEL_FILE,
    MODEL_INDEX_FILE,
    STATS_FILE,
    checkpoint_config,
    read_safetensors,
    write_safetensors,
)
from chi0.policy.model import FlowMatchingPolicy
from chi0.utils import read_json, write_json


def save_stats(path: str | os.PathLike[str], stats: Mapping[str, Mapping[str, Any]]) -> Path:
    """`{feature: {stat: array}}` -> `stats.safetensors` with keys `<feature>/<stat>` (float32)."""
    flat = {f"{feat}/{name}": torch.as_tensor(np.asarray(v, dtype=np.float32)).reshape(-1)
            for feat, per in stats.items() for name, v in per.items()}
    return write_safetensors(path, flat)


def load_stats(path: str | os.PathLike[str]) -> dict[str, dict[str, np.ndarray]]:
    """Inverse of `save_stats` (the stat name is after the last '/')."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, t in read_safetensors(Path(path)).items():
        if "/" not in key:
            raise ValueError(f"{path}: key {key!r} is not '<feature>/<stat>'")
        feat, name = key.rsplit("/", 1)
        out.setdefault(feat, {})[name] = t.numpy().astype(np.float32)
    return out


def load_state_dict(folder: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """Read `model.safetensors`, or every shard named by `model.safetensors.index.json`."""
    folder = Path(folder)
    single, index = folder / MODEL_FILE, folder / MODEL_INDEX_FILE
    if single.is_file():
        return read_safetensors(single)
    if index.is_file():
        idx = read_json(index)
        weight_map = idx.get("weight_map") if isinstance(idx, dict) else None
        if not isinstance(weight_map, dict):
            raise ValueError(f"{index}: expected a 'weight_map' object")
        state: dict[str, torch.Tensor] = {}
        for shard in sorted(set(weight_map.values())):
            state.update(read_safetensors(folder / shard))
        missing = sorted(set(weight_map) - set(state))
        if missing:
            raise KeyError(f"{index}: tensors {missing[:5]} listed but absent from their shards")
        return state
    raise FileNotFoundError(f"{folder}: missing {MODEL_FILE} (or {MODEL_INDEX_FILE})")


def read_checkpoint_config(folder: str | os.PathLike[str]) -> dict[str, Any]:
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"checkpoint folder {folder}: not found")
    path = folder / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint folder {folder}: missing {CONFIG_FILE}")
    cfg = read_json(path)
    if not isinstance(cfg, dict) or cfg.get(CHECKPOINT_TAG) != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not a chi0 checkpoint (expected \"{CHECKPOINT_TAG}\": {CHECKPOINT_VERSION})")
    if "policy_type" not in cfg:
        raise KeyError(f"{path}: missing 'policy_type'")
    return cfg


def save_checkpoint(model: torch.nn.Module, folder: str | os.PathLike[str], *,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write `model` (a FlowMatchingPolicy) as a checkpoint folder; existing files are replaced atomically."""
    if not isinstance(model, FlowMatchingPolicy):
        raise TypeError(f"save_checkpoint: expected a FlowMatchingPolicy, got {type(model).__name__}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_safetensors(folder / MODEL_FILE, model.state_dict())
    save_stats(folder / STATS_FILE, model.get_stats())
    write_json(folder / CONFIG_FILE, checkpoint_config(POLICY_TYPE, policy=model.config.to_json(), extra=extra or {}))
    return folder


def load_checkpoint(folder: str | os.PathLike[str], *, map_location: str | torch.device = "cpu"
                    ) -> torch.nn.Module:
    """Rebuild the model in `folder` from its config, weights and stats (strict: every tensor must match)."""
    folder = Path(folder)
    cfg = read_checkpoint_config(folder)
    if cfg["policy_type"] != POLICY_TYPE:
        raise ValueError(f"{folder / CONFIG_FILE}: policy_type {cfg['policy_type']!r} is not loadable here "
                         f"(expected {POLICY_TYPE!r})")
    if "policy" not in cfg:
        raise KeyError(f"{folder / CONFIG_FILE}: missing 'policy'")
    pcfg = PolicyConfig.from_json(cfg["policy"])
    if pcfg.image_encoder == "backbone" and pcfg.backbone_config is None:
        raise KeyError(f"{folder / CONFIG_FILE}: policy.backbone_config missing for a backbone policy")
    model = FlowMatchingPolicy(pcfg)
    stats_path = folder / STATS_FILE
    if not stats_path.is_file():
        raise FileNotFoundError(f"checkpoint folder {folder}: missing {STATS_FILE}")
    try:
        model.load_stats(load_stats(stats_path))
    except (KeyError, ValueError) as exc:
        raise type(exc)(f"{stats_path}: {exc.args[0]}") from None
    state = load_state_dict(folder)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise KeyError(f"{folder / MODEL_FILE}: does not match {CONFIG_FILE}: missing tensors {missing[:5]}, "
                       f"unexpected tensors {unexpected[:5]}")
    for k, v in state.items():
        if tuple(v.shape) != tuple(expected[k].shape):
            raise ValueError(f"{folder / MODEL_FILE}: tensor {k!r} has shape {tuple(v.shape)}, {CONFIG_FILE} "
                             f"implies {tuple(expected[k].shape)}")
    model.load_state_dict(state, strict=True)
    return model.to(map_location).eval()
