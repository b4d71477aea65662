"""The layout of a chi0 model folder: file names, the config marker, safetensors read/write.

Policy checkpoints, merged checkpoints, advantage estimators, pretrained backbones and the
trainer's resume state are all folders of the same shape — `config.json` (metadata, written
last so its presence marks a complete folder) beside safetensors tensor files, and for a
trained model the trainer's provenance (`train_log.jsonl`, `loss_curve.png`,
`train_result.json`). The names and the two tensor-file functions live here once; every
module that writes or reads such a folder imports them instead of spelling them.

No pickle anywhere: tensors go to safetensors, metadata to JSON, each file written atomically.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from chi0.utils import atomic_write_bytes

__all__ = [
    "CHECKPOINT_TAG",
    "CHECKPOINT_VERSION",
    "CONFIG_FILE",
    "LOSS_CURVE_FILE",
    "MERGE_RESULT_FILE",
    "MODEL_FILE",
    "MODEL_INDEX_FILE",
    "STATS_FILE",
    "TRAINING_FILES",
    "TRAIN_LOG_FILE",
    "TRAIN_RESULT_FILE",
    "checkpoint_config",
    "read_safetensors",
    "write_safetensors",
]

CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
MODEL_INDEX_FILE = "model.safetensors.index.json"
STATS_FILE = "stats.safetensors"

CHECKPOINT_TAG = "chi0_checkpoint"
"""The key in `config.json` that marks a chi0 model folder (its value is the layout version)."""
CHECKPOINT_VERSION = 1

TRAIN_LOG_FILE = "train_log.jsonl"
LOSS_CURVE_FILE = "loss_curve.png"
TRAIN_RESULT_FILE = "train_result.json"
TRAINING_FILES = (TRAIN_LOG_FILE, LOSS_CURVE_FILE, TRAIN_RESULT_FILE)
"""The provenance of one training run: a model that was not trained this way (a merge) has none."""
MERGE_RESULT_FILE = "merge_result.json"
"""A merged checkpoint's own provenance: its candidates, α and method."""


def checkpoint_config(policy_type: str, **fields: object) -> dict[str, object]:
    """The `config.json` payload of a chi0 model folder: the marker, the model type, then `fields`."""
    return {CHECKPOINT_TAG: CHECKPOINT_VERSION, "policy_type": policy_type, **fields}


def read_safetensors(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file; a missing or corrupt file is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        return st_load(path.read_bytes())
    except (SafetensorError, ValueError) as exc:
        raise ValueError(f"{path}: not a valid safetensors file ({exc})") from None


def write_safetensors(path: str | os.PathLike[str], tensors: Mapping[str, torch.Tensor],
                      metadata: dict[str, str] | None = None) -> Path:
    """Write tensors to a safetensors file atomically (contiguous CPU copies)."""
    data = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    atomic_write_bytes(path, st_save(data, metadata=metadata))
    return Path(path)
