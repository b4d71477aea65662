"""`TrainConfig`: optimisation, logging and data options for `fit` and `train_policy`.

The defaults are sized for the simulated benchmark on a 2-core CPU (a state-observation
policy in a few minutes); the paper's fine-tuning table (AdamW, cosine decay, gradient
clip 1.0, batch 128, lr 2.5e-5 for a pretrained VLA) is reachable by overrides.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from chi0.policy.config import PolicyConfig
from chi0.utils.config import from_dict

# Passes over the data `chi0 train` makes when no step count is given, read off the learning curves of
# docs/train.md (batch 256): transfer_cube 48 / 64 / 74 / 82 % success at 21 / 37 / 78 / 143 epochs, handover_bin
# 6 / 26 / 38 % at 17 / 39 / 70 — competence on both from ~60 (4 min on one core for 10k frames); a fixed step
# count starves a large dataset and overtrains a small one.
DEFAULT_EPOCHS = 60.0


@dataclass(frozen=True)
class TrainConfig:
    """Options for `chi0.train.fit` (optimisation) and `chi0.train.train_policy` (data, policy)."""

    # optimisation
    steps: int | None = None  # None: sized from `epochs` over the training items (printed when training starts)
    epochs: float = DEFAULT_EPOCHS  # passes over the training items when `steps` is None
    batch_size: int = 256  # the default preset's tuned pair (chi0.train.presets.PRESET_OPTIM)
    lr: float = 4e-3
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int = 100
    min_lr_ratio: float = 0.05  # cosine decays lr to lr * min_lr_ratio at `steps`
    grad_clip: float = 1.0
    ema_decay: float | None = None  # e.g. 0.999; the saved model is then the EMA
    mixed_precision: str = "no"  # "no" | "bf16" (autocast)
    device: str = "auto"  # "auto" | "cpu" (force CPU even with a GPU)
    seed: int = 0
    max_time_s: float | None = None  # time budget: the schedule ends and the run stops (and saves) by then

    # bookkeeping
    log_every: int = 25
    val_every: int = 250
    val_batches: int = 8
    checkpoint_every: int = 0  # 0: only the final checkpoint (plus training state for resume)
    keep_checkpoints: int = 2  # periodic snapshots kept under checkpoints/
    resume: bool = False  # continue from out_dir/training_state if present
    plot: bool = True
    num_workers: int = 0

    # data (train_policy only)
    val_fraction: float = 0.1  # held-out episodes for the validation loss
    val_dataset: str | None = None  # or a separate dataset for validation (e.g. DAgger data)
    use_environment_state: bool = True
    cameras: list[str] | None = None  # None: every camera of the dataset; [] for state-only
    init_checkpoint: str | None = None  # fine-tune from this chi0 checkpoint's weights (a shared pretrained base)
    advantage: str = "auto"  # "auto" (condition iff the dataset has advantage_indicator) | "on" | "off"
    stats_samples: int = 4096  # items used to compute stats the dataset lacks (e.g. delta actions)
    policy: PolicyConfig = field(default_factory=PolicyConfig)

    def __post_init__(self) -> None:  # a TrainConfig that exists is a valid one (chi0.utils.config)
        if (self.steps is not None and self.steps < 1) or self.batch_size < 1:
            raise ValueError(f"train: steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        if not self.epochs > 0:
            raise ValueError(f"train.epochs: expected > 0, got {self.epochs}")
        if self.max_time_s is not None and not self.max_time_s > 0:
            raise ValueError(f"train.max_time_s: expected > 0 seconds, got {self.max_time_s}")
        if self.mixed_precision not in ("no", "bf16"):
            raise ValueError(f"train.mixed_precision: expected 'no' or 'bf16', got {self.mixed_precision!r}")
        if self.device not in ("auto", "cpu"):
            raise ValueError(f"train.device: expected 'auto' or 'cpu', got {self.device!r}")
        if self.advantage not in ("auto", "on", "off"):
            raise ValueError(f"train.advantage: expected 'auto', 'on' or 'off', got {self.advantage!r}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"train.ema_decay: expected in (0, 1), got {self.ema_decay}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"train.val_fraction: expected in [0, 1), got {self.val_fraction}")

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["policy"] = self.policy.to_json()
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        if isinstance(d.get("policy"), dict):  # a checkpoint's policy section: old ones lack newer fields
            d["policy"] = PolicyConfig.from_json(d["policy"])
        return from_dict(cls, d)


def _parse_value(text: str, current: Any) -> Any:
    import json

    if text.lower() in ("none", "null"):
        return None
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {text!r}")
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    if isinstance(current, float) and isinstance(value, int):
        value = float(value)
    if isinstance(current, list | tuple) and isinstance(value, str):
        value = [v for v in value.split(",") if v]
    if isinstance(current, tuple) and isinstance(value, list):
        value = tuple(value)
    return value


def apply_overrides(config: TrainConfig, overrides: list[str]) -> TrainConfig:
    """`config` with `key=value` overrides (`steps=500`, `policy.dim=64`, `cameras=[]`): a new, validated copy.

    All overrides are gathered first and each section is rebuilt once (`dataclasses.replace`), so a pair that is
    only valid together (`policy.chunk_length=10 policy.action_patch=5`) is checked as the whole it is.
    """
    changes: dict[tuple[str, ...], dict[str, Any]] = {}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value")
        key, text = item.split("=", 1)
        target: Any = config
        parts = tuple(key.strip().split("."))
        for p in parts[:-1]:
            if not dataclasses.is_dataclass(getattr(target, p, None)):
                raise KeyError(f"override {item!r}: {p!r} is not a config section")
            target = getattr(target, p)
        name = parts[-1]
        if name not in {f.name for f in fields(target)}:
            raise KeyError(f"override {item!r}: unknown field {name!r} of {type(target).__name__}")
        try:
            changes.setdefault(parts[:-1], {})[name] = _parse_value(text, getattr(target, name))
        except ValueError as exc:
            raise ValueError(f"override {item!r}: {exc}") from None
    return _replace_at(config, (), changes)


def _replace_at(obj: Any, path: tuple[str, ...], changes: dict[tuple[str, ...], dict[str, Any]]) -> Any:
    """`obj` (the section at `path`) with its own changes and its changed subsections, rebuilt once."""
    mine = dict(changes.get(path, {}))
    for sub in {p[len(path)] for p in changes if len(p) > len(path) and p[:len(path)] == path}:
        mine[sub] = _replace_at(getattr(obj, sub), (*path, sub), changes)
    return dataclasses.replace(obj, **mine) if mine else obj
