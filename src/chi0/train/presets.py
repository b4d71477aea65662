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

# learning rate each preset was tuned with on this CPU (batch 64)
PRESET_LR: dict[str, float] = {"default": 1e-3, "transformer50": 1e-3, "transformer10": 1e-3, "mlp": 1e-3}


def policy_preset(name: str, base: PolicyConfig | None = None) -> PolicyConfig:
    """`base` (default: `PolicyConfig()`) with the named preset's architecture fields."""
    if name not in PRESETS:
        raise KeyError(f"policy preset {name!r}: expected one of {sorted(PRESETS)}")
    return dataclasses.replace(base or PolicyConfig(), **PRESETS[name])


def preset_lr(name: str) -> float:
    if name not in PRESET_LR:
        raise KeyError(f"policy preset {name!r}: expected one of {sorted(PRESET_LR)}")
    return PRESET_LR[name]
