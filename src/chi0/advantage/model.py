"""The advantage estimator: three variants behind one module.

- `stage`  — f(oₜ, oₜ₊Δ, g): progress from oₜ to oₜ₊Δ measured in units of the current
  stage (S·Δprogress, clipped), with the stage g = k/S an explicit input (χ0's method);
- `direct` — f(oₜ, oₜ₊Δ): global progress difference (the paper's "Direct" ablation);
- `value`  — V(oₜ): progress itself; A = V(oₜ₊Δ) − V(oₜ) (π*0.6 / RECAP-style baseline).

All share the observation encoder (state MLP; each camera through the policy's small CNN,
`chi0.policy.backbone.SmallCNN`) and end in tanh, so every output lies in [−1, 1]. The
state is normalised with statistics stored in the module's buffers, so a checkpoint is
self-contained: `config.json` + `model.safetensors`, no pickle.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from chi0.keys import STATE_KEY
from chi0.policy.backbone import SmallCNN, build_backbone, load_backbone
from chi0.policy.folder import CONFIG_FILE, MODEL_FILE, read_safetensors, write_safetensors
from chi0.utils import read_json, write_json
from chi0.utils.config import coerce, from_dict, to_dict

Variant = Literal["stage", "direct", "value"]
VARIANTS: tuple[str, ...] = ("stage", "direct", "value")
CHECKPOINT_TAG = "chi0_advantage_estimator"
# Keys an estimator's config.json may hold for fields removed since it was written: none so far (every field
# since the first estimator still exists); a field removed later is named here so old checkpoints still load.
LEGACY_CONFIG_KEYS: tuple[str, ...] = ()


@dataclass(frozen=True)
class EstimatorConfig:
    """Shape and size of an estimator; stored as `config.json` beside the weights."""

    variant: str = "stage"
    state_dim: int = 14
    num_stages: int = 1
    hidden_dim: int = 256
    depth: int = 3
    camera_keys: tuple[str, ...] = ()
    image_size: tuple[int, int] = (64, 64)
    image_channels: int = 32
    dropout: float = 0.0
    state_keys: tuple[str, ...] = (STATE_KEY,)
    progress_key: str = "stage_formula"
    image_encoder: str = "cnn"  # "cnn" (the policy's small CNN) | "backbone" (a pretrained ResNet-style folder)
    backbone_path: str | None = None  # folder with config.json + model.safetensors (read when building)
    backbone_config: dict | None = None  # the backbone's architecture, recorded so a checkpoint rebuilds it
    freeze_backbone: bool = True

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.image_encoder not in ("cnn", "backbone"):
            raise ValueError(f"image_encoder must be 'cnn' or 'backbone', got {self.image_encoder!r}")
        if self.image_encoder == "backbone" and self.camera_keys and not (self.backbone_path or
                                                                          self.backbone_config):
            raise ValueError("image_encoder='backbone' needs backbone_path (a folder written by save_backbone)")
        if self.num_stages < 1:
            raise ValueError(f"num_stages must be >= 1, got {self.num_stages}")
        coerce(self, "camera_keys", tuple(self.camera_keys))
        coerce(self, "image_size", tuple(int(v) for v in self.image_size))
        coerce(self, "state_keys", tuple(self.state_keys))

    @property
    def target_scale(self) -> float:
        """Factor from global progress to the variant's target units (S for `stage`, else 1)."""
        return float(self.num_stages) if self.variant == "stage" else 1.0


def _mlp(in_dim: int, hidden: int, out_dim: int, depth: int, dropout: float = 0.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(max(depth - 1, 1)):
        layers += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.GELU()]
        if dropout:
            layers.append(nn.Dropout(dropout))
        d = hidden
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class _FrozenAware(nn.Sequential):
    """Backbone + projection; a frozen backbone stays in eval mode (BatchNorm statistics untouched)."""

    def __init__(self, backbone: nn.Module, proj: nn.Module, frozen: bool) -> None:
        super().__init__(backbone, proj)
        self.frozen = frozen
        if frozen:
            for p in backbone.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> _FrozenAware:
        super().train(mode)
        if self.frozen:
            self[0].eval()
        return self


def _pretrained_encoder(cfg: EstimatorConfig, backbone: nn.Module | None) -> nn.Module:
    """The policy layer's pretrained backbone (real loading code) followed by a projection.

    When building for training `backbone` holds the weights read from `backbone_path`
    (`AdvantageEstimator` loads them); a saved estimator rebuilds the architecture from
    `backbone_config` and gets every weight from its own file.
    """
    if backbone is None:
        backbone = build_backbone(cfg.backbone_config)  # type: ignore[arg-type]
    return _FrozenAware(backbone, nn.Linear(backbone.out_dim, cfg.hidden_dim), cfg.freeze_backbone)


class ObservationEncoder(nn.Module):
    """Normalised state through an MLP, each camera through a shared CNN, concatenated and projected."""

    def __init__(self, cfg: EstimatorConfig, backbone: nn.Module | None = None) -> None:
        super().__init__()
        self.camera_keys = cfg.camera_keys
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.state_mlp = _mlp(cfg.state_dim, cfg.hidden_dim, cfg.hidden_dim, 2)
        in_dim = cfg.hidden_dim
        if cfg.camera_keys and cfg.image_encoder == "backbone":
            self.cnn = _pretrained_encoder(cfg, backbone)
            in_dim += cfg.hidden_dim * len(cfg.camera_keys)
        elif cfg.camera_keys:

            c = cfg.image_channels
            self.cnn = SmallCNN([c, c, 2 * c, 2 * c], cfg.hidden_dim)
            in_dim += cfg.hidden_dim * len(cfg.camera_keys)
        self.out = nn.Sequential(nn.GELU(), nn.Linear(in_dim, cfg.hidden_dim))

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        state = (obs["state"].float() - self.state_mean) / self.state_std
        feats = [self.state_mlp(state)]
        for cam in self.camera_keys:
            img = obs[f"images.{cam}"]
            if img.dtype == torch.uint8:  # [B, H, W, 3] uint8 -> [B, 3, H, W] float in [0, 1]
                img = img.permute(0, 3, 1, 2).float() / 255.0
            feats.append(self.cnn(img))
        return self.out(torch.cat(feats, dim=-1))


def split_obs(batch: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    """The observation of one side of a pair: keys `<prefix>.state`, `<prefix>.images.<cam>`."""
    n = len(prefix) + 1
    return {k[n:]: v for k, v in batch.items() if k.startswith(prefix + ".")}


class AdvantageEstimator(nn.Module):
    """One module for the three variants; `compute_loss(batch)` is what the shared trainer calls."""

    def __init__(self, config: EstimatorConfig) -> None:
        super().__init__()
        backbone = None
        if config.camera_keys and config.image_encoder == "backbone" and config.backbone_config is None:
            backbone, arch = load_backbone(config.backbone_path)  # type: ignore[arg-type]
            # the architecture recorded in config.json, so a saved estimator rebuilds it
            config = dataclasses.replace(config, backbone_config=dict(arch))
        self.config = config
        self.encoder = ObservationEncoder(config, backbone)
        h = config.hidden_dim
        if config.variant == "value":
            self.head = _mlp(h, h, 1, config.depth, config.dropout)
        else:
            extra = 1 if config.variant == "stage" else 0
            self.head = _mlp(3 * h + extra, h, 1, config.depth, config.dropout)

    @property
    def variant(self) -> str:
        return self.config.variant

    def set_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Store the state statistics (std floored so constant features do not blow up)."""
        self.encoder.state_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.encoder.state_std.copy_(torch.as_tensor(np.maximum(std, 1e-3), dtype=torch.float32))

    def value(self, obs: dict[str, Tensor]) -> Tensor:
        """V(o) in [−1, 1] ([B]); only the `value` variant has one."""
        if self.variant != "value":
            raise ValueError(f"estimator variant {self.variant!r} has no value head (only 'value' does)")
        return torch.tanh(self.head(self.encoder(obs)).squeeze(-1))

    def pair(self, obs_a: dict[str, Tensor], obs_b: dict[str, Tensor], stage: Tensor | None = None) -> Tensor:
        """f(o_a, o_b[, g]) in [−1, 1] ([B]) for the pairwise variants."""
        if self.variant == "value":
            raise ValueError("the 'value' variant has no pairwise head; use advantage()")
        ha, hb = self.encoder(obs_a), self.encoder(obs_b)
        parts = [ha, hb, hb - ha]
        if self.variant == "stage":
            if stage is None:
                raise ValueError("the 'stage' variant needs the stage g = k/S of the first frame")
            parts.append(stage.float().reshape(-1, 1))
        return torch.tanh(self.head(torch.cat(parts, dim=-1)).squeeze(-1))

    def advantage(self, obs_a: dict[str, Tensor], obs_b: dict[str, Tensor], stage: Tensor | None = None) -> Tensor:
        """Advantage from o_a to o_b in the variant's units, in [−1, 1] ([B])."""
        if self.variant == "value":
            both = {k: torch.cat([obs_a[k], obs_b[k]]) for k in obs_a}
            v = self.value(both)
            va, vb = v.chunk(2)
            return (vb - va).clamp(-1.0, 1.0)
        return self.pair(obs_a, obs_b, stage)

    def compute_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """MSE to the pair's target (pairwise variants) or to both frames' progress (`value`)."""
        obs_a, obs_b = split_obs(batch, "obs_a"), split_obs(batch, "obs_b")
        if self.variant == "value":
            both = {k: torch.cat([obs_a[k], obs_b[k]]) for k in obs_a}
            target = torch.cat([batch["progress_a"], batch["progress_b"]]).float()
            return torch.mean((self.value(both) - target) ** 2)
        pred = self.pair(obs_a, obs_b, batch.get("stage"))
        return torch.mean((pred - batch["target"].float()) ** 2)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.compute_loss(batch)


# ----------------------------------------------------------------------------- checkpoints


@dataclass
class EstimatorCheckpoint:
    """What `save_estimator` writes into config.json beside the weights."""

    config: EstimatorConfig
    training: dict[str, Any] = field(default_factory=dict)


def save_estimator(model: AdvantageEstimator, out_dir: str | os.PathLike[str],
                   training: dict[str, Any] | None = None) -> Path:
    """Write `config.json` + `model.safetensors` (atomically, each file) into `out_dir`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_safetensors(out / MODEL_FILE, model.state_dict())
    cfg = to_dict(model.config)
    write_json(out / CONFIG_FILE, {CHECKPOINT_TAG: 1, "config": cfg, "training": training or {}})
    return out


def load_estimator(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> AdvantageEstimator:
    """Load an estimator folder written by `save_estimator` (or by `chi0 advantage train`)."""
    path = Path(path)
    cfg_path = path / CONFIG_FILE
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path}: estimator config not found (is {path} an estimator folder?)")
    meta = read_json(cfg_path)
    if not isinstance(meta, dict) or meta.get(CHECKPOINT_TAG) != 1 or "config" not in meta:
        raise ValueError(f"{cfg_path}: not a chi0 advantage estimator config (missing {CHECKPOINT_TAG!r}: 1)")
    # every field an estimator was ever saved with is still a field (none removed), so nothing is dropped:
    # an unknown key is a file from elsewhere or a newer chi0, refused by name
    cfg = from_dict(EstimatorConfig, meta["config"], where=f"{cfg_path}: config", legacy=LEGACY_CONFIG_KEYS)
    model = AdvantageEstimator(cfg)
    weights = path / MODEL_FILE
    if not weights.is_file():
        raise FileNotFoundError(f"{weights}: estimator weights not found")
    state = read_safetensors(weights)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise KeyError(f"{weights}: weights do not match config (missing {missing[:5]}, unexpected {unexpected[:5]})")
    return model.to(device).eval()
