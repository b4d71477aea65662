"""Image encoders: the default small CNN and a pretrained-backbone path.

A *backbone folder* holds `config.json` (`{"architecture": "chi0_resnet", "widths": [...],
"blocks": [...], ...}`) and `model.safetensors` with that network's weights — no timm or
torchvision needed, no pickle. `load_backbone(folder)` builds the architecture and loads the
weights strictly (a missing or unexpected tensor is an error naming the key).
`save_backbone(folder, module)` writes such a folder, e.g. from weights converted elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from chi0.policy.folder import CONFIG_FILE, MODEL_FILE, read_safetensors, write_safetensors
from chi0.utils import atomic_dir, read_json, write_json

ARCHITECTURES = ("chi0_resnet",)


class SmallCNN(nn.Module):
    """Strided conv stack + spatial soft-argmax-free global pooling -> one token of width `dim`."""

    def __init__(self, channels: list[int], dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2), nn.GroupNorm(min(8, c), c), nn.SiLU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        # mean and max pooling keep both "how much" and "where the strongest response is"
        self.proj = nn.Linear(2 * c_in, dim)

    def pooled(self, img: torch.Tensor) -> torch.Tensor:
        """The pooled conv features `[B, 2C]` that `proj` maps to the token (split out so sampling
        can run `proj` per row, see `chi0.policy.model.rowwise`)."""
        f = self.net(img * 2.0 - 1.0)
        return torch.cat([f.mean(dim=(2, 3)), f.amax(dim=(2, 3))], dim=-1)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pooled(img))


class _BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class ResNetBackbone(nn.Module):
    """ResNet-18-shaped feature extractor (widths/blocks configurable); output `[B, widths[-1]]`.

    Parameter names follow torchvision's ResNet (`conv1`, `bn1`, `layer1.0.conv1`, ...)
    so converted torchvision weights load with the same keys.
    """

    def __init__(self, widths: list[int], blocks: list[int], mean: list[float] | None = None,
                 std: list[float] | None = None) -> None:
        super().__init__()
        if len(widths) != len(blocks):
            raise ValueError(f"backbone: widths {widths} and blocks {blocks} must have the same length")
        self.out_dim = widths[-1]
        self.conv1 = nn.Conv2d(3, widths[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(widths[0])
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c_in = widths[0]
        for i, (w, n) in enumerate(zip(widths, blocks)):
            stage = [_BasicBlock(c_in if j == 0 else w, w, 2 if (j == 0 and i > 0) else 1) for j in range(n)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*stage))
            c_in = w
        self.num_stages = len(widths)
        self.register_buffer("pixel_mean", torch.tensor(mean or [0.485, 0.456, 0.406]).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("pixel_std", torch.tensor(std or [0.229, 0.224, 0.225]).view(1, 3, 1, 1),
                             persistent=False)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        x = (img - self.pixel_mean) / self.pixel_std
        x = self.maxpool(torch.relu(self.bn1(self.conv1(x))))
        for i in range(self.num_stages):
            x = getattr(self, f"layer{i + 1}")(x)
        return x.mean(dim=(2, 3))


def build_backbone(config: dict[str, Any]) -> ResNetBackbone:
    arch = config.get("architecture")
    if arch not in ARCHITECTURES:
        raise ValueError(f"backbone config: architecture {arch!r} not supported (expected one of {ARCHITECTURES})")
    try:
        return ResNetBackbone(list(config["widths"]), list(config["blocks"]), config.get("mean"), config.get("std"))
    except KeyError as exc:
        raise KeyError(f"backbone config: missing field {exc.args[0]!r}") from None


def read_backbone_config(folder: str | os.PathLike[str]) -> dict[str, Any]:
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"backbone folder {folder}: not found")
    cfg = read_json(folder / CONFIG_FILE)
    if not isinstance(cfg, dict):
        raise ValueError(f"{folder / CONFIG_FILE}: expected a JSON object")
    return cfg


def load_backbone(folder: str | os.PathLike[str]) -> tuple[ResNetBackbone, dict[str, Any]]:
    """Build the backbone described in `folder/config.json` and load `folder/model.safetensors` strictly."""
    folder = Path(folder)
    cfg = read_backbone_config(folder)
    module = build_backbone(cfg)
    weights = folder / MODEL_FILE
    if not weights.is_file():
        raise FileNotFoundError(f"backbone folder {folder}: missing {MODEL_FILE}")
    state = read_safetensors(weights)
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise KeyError(f"{weights}: missing tensors {missing[:5]}, unexpected tensors {unexpected[:5]}")
    for k, v in state.items():
        if tuple(v.shape) != tuple(expected[k].shape):
            raise ValueError(f"{weights}: tensor {k!r} has shape {tuple(v.shape)}, expected "
                             f"{tuple(expected[k].shape)}")
    module.load_state_dict(state, strict=True)
    return module, cfg


def save_backbone(folder: str | os.PathLike[str], module: ResNetBackbone, config: dict[str, Any],
                  *, overwrite: bool = False) -> Path:
    """Write a backbone folder (config.json + model.safetensors) atomically."""
    with atomic_dir(folder, overwrite=overwrite) as tmp:
        write_json(tmp / CONFIG_FILE, config)
        write_safetensors(tmp / MODEL_FILE, module.state_dict())
    return Path(folder)
