"""Named policy architectures, so results can name the model they came from and be compared with it.

`default` is what `chi0 train` builds today; `transformer50` is the architecture every chi0 checkpoint had
before the cheaper step (attention over all 50 action tokens) — kept so old results can be reproduced
and compared, and old checkpoints load as it (`chi0.policy.config.LEGACY_ARCHITECTURE`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from chi0.policy.config import LEGACY_ARCHITECTURE, PolicyConfig

PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "transformer50": dict(LEGACY_ARCHITECTURE),
    "transformer10": {"expert": "transformer", "action_patch": 5, "input_skip": True},
    "mlp": {"expert": "mlp", "input_skip": True},
}


@dataclasses.dataclass(frozen=True)
class PresetOptim:
    """The batch size and learning rate a preset was tuned with on a 2-core CPU.

    The cheap experts gain most per sample at a large batch (one thread, quiet machine: 2,900 samples/s at
    batch 64, 5,200 at 256, where transformer50 stays at ~930), and at equal samples batch 256 with the
    learning rate scaled linearly (4e-3) reaches the validation loss of batch 64 at 1e-3 (docs/train.md)."""

    batch_size: int
    lr: float


PRESET_OPTIM: dict[str, PresetOptim] = {
    "default": PresetOptim(256, 4e-3),
    "transformer50": PresetOptim(64, 1e-3),
    "transformer10": PresetOptim(256, 4e-3),
    "mlp": PresetOptim(256, 4e-3),
}


def policy_preset(name: str, base: PolicyConfig | None = None) -> PolicyConfig:
    """`base` (default: `PolicyConfig()`) with the named preset's architecture fields."""
    if name not in PRESETS:
        raise KeyError(f"policy preset {name!r}: expected one of {sorted(PRESETS)}")
    return dataclasses.replace(base or PolicyConfig(), **PRESETS[name])


def preset_optim(name: str) -> PresetOptim:
    """The batch size and learning rate preset `name` was tuned with."""
    if name not in PRESET_OPTIM:
        raise KeyError(f"policy preset {name!r}: expected one of {sorted(PRESET_OPTIM)}")
    return PRESET_OPTIM[name]
