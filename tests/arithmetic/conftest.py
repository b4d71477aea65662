"""Helpers for the Model Arithmetic tests: small synthetic checkpoints on disk."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file


def make_tensors(seed: int, *, int_seed: int = 0) -> dict[str, torch.Tensor]:
    """Mixed dtypes, odd sizes, a 0-d and an empty tensor, integer and bool buffers."""
    g = torch.Generator().manual_seed(seed)
    gi = torch.Generator().manual_seed(int_seed)
    return {
        "enc.weight": torch.randn(37, 23, generator=g),
        "enc.bias": torch.randn(23, generator=g),
        "dec.weight": torch.randn(64, 50, generator=g).to(torch.bfloat16),
        "dec.scale": torch.randn(7, generator=g).to(torch.float16),
        "head.w64": torch.randn(5, 3, generator=g).to(torch.float64),
        "temperature": torch.randn((), generator=g),
        "empty": torch.zeros(0, 4),
        "steps": torch.randint(0, 1000, (3,), generator=gi),
        "mask": torch.randint(0, 2, (11,), generator=gi).bool(),
    }


def write_chi0(root: Path, tensors: dict[str, torch.Tensor], *, shards: int = 1, stats_seed: int = 0) -> Path:
    """A chi0-format checkpoint (config.json, model.safetensors or shards + index, stats.safetensors)."""
    root.mkdir(parents=True)
    keys = list(tensors)
    if shards == 1:
        save_file(tensors, str(root / "model.safetensors"), metadata={"format": "pt"})
    else:
        weight_map = {}
        for s in range(shards):
            name = f"model-{s + 1:05d}-of-{shards:05d}.safetensors"
            part = {k: tensors[k] for k in keys[s::shards]}
            save_file(part, str(root / name), metadata={"format": "pt"})
            weight_map.update({k: name for k in part})
        (root / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    g = torch.Generator().manual_seed(1000 + stats_seed)
    stats = {f"{f}/{s}": torch.randn(6, generator=g) for f in ("action", "observation.state")
             for s in ("mean", "std", "q01", "q99")}
    save_file(stats, str(root / "stats.safetensors"))
    (root / "config.json").write_text(json.dumps({"chi0_checkpoint": 1, "policy_type": "test"}))
    (root / "notes.txt").write_text("copied from the first candidate\n")
    return root


@pytest.fixture
def chi0_candidates(tmp_path: Path) -> list[Path]:
    """Three chi0 checkpoints with the same tensors; the second one sharded differently."""
    return [write_chi0(tmp_path / f"c{i}", make_tensors(i), shards=[1, 3, 2][i], stats_seed=i) for i in range(3)]


@pytest.fixture
def tensors_fn():
    return make_tensors


@pytest.fixture
def write_chi0_fn():
    return write_chi0
