"""Loss hook for LeRobot ACT policies: `chi0 merge --loss chi0.arithmetic.lerobot_act:act_loss`.

Runs where `lerobot` (0.4.x) is importable — e.g. chi0 installed in your LeRobot environment, or the side
venv `make lerobot-venv` builds (`PYTHONPATH=src .venv-lerobot/bin/python -m chi0 merge ...`). The policy
and its preprocessor are loaded once from the first candidate; each call then

1. loads the state's mixed normaliser statistics (`@stats/<processor state file>/<key>`) into the
   preprocessor's normaliser step, so a mix is validated with the statistics its merged folder will carry;
2. normalises each fixed batch with that preprocessor (LeRobot's own code);
3. returns ACT's own training loss (L1 on the un-padded chunk, + KL·weight with the VAE) in eval mode
   (no dropout), computed with `torch.func.functional_call` on the state's tensors — so it is
   differentiable in them and the gradient-descent strategies work too.

ACT's loss is deterministic in eval mode, so chi0's fixed flow noise is not needed here.
"""

from __future__ import annotations

import json
import os
import sys
import types
from pathlib import Path
from typing import Any

import torch

from chi0.arithmetic.loss_hook import LossContext

PREPROCESSOR_CONFIG = "policy_preprocessor.json"


def import_lerobot() -> None:
    """Import LeRobot the way the side venv needs: offline hub, no torchvision C-op registrations (the PyPI
    torchvision wheel cannot load its ops beside CPU torch, and ACT without a vision backbone needs none)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    sys.modules.setdefault("torchvision._meta_registrations", types.ModuleType("torchvision._meta_registrations"))
    try:
        import lerobot  # noqa: F401
    except ImportError as exc:
        raise ValueError("chi0.arithmetic.lerobot_act needs LeRobot (pip install lerobot, or `make lerobot-venv` "
                         f"and run chi0 with .venv-lerobot/bin/python): {exc}") from None


def _load(checkpoint: Path) -> dict[str, Any]:
    import_lerobot()
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    policy = ACTPolicy.from_pretrained(str(checkpoint))
    policy.eval()
    pre, _post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    steps: dict[str, Any] = {}  # state file name -> the preprocessor step holding it
    config_path = checkpoint / PREPROCESSOR_CONFIG
    if config_path.is_file():
        for i, step in enumerate(json.loads(config_path.read_text(encoding="utf-8")).get("steps", [])):
            if step.get("state_file"):
                steps[step["state_file"]] = pre.steps[i]
    return {"policy": policy, "pre": pre, "steps": steps}


def _normalised(pre: Any, batch: dict[str, Any]) -> dict[str, Any]:
    raw = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
    out = pre(raw)
    out["action_is_pad"] = batch["action_is_pad"]
    return out


def act_loss(state: dict[str, torch.Tensor], batches: list[dict[str, Any]], context: LossContext) -> torch.Tensor:
    """Mean ACT training loss of `state` (weights + mixed statistics) over `batches`."""
    if "act" not in context.cache:
        context.cache["act"] = _load(Path(context.checkpoint))
    act = context.cache["act"]
    weights, stats = context.split(state)
    for fname, tensors in stats.items():
        step = act["steps"].get(fname)
        if step is not None:  # postprocessor stats do not enter the training loss
            step.load_state_dict({k: t.detach() for k, t in tensors.items()})
    policy = act["policy"]
    total = None
    for batch in batches:
        loss, _info = torch.func.functional_call(policy, weights, (_normalised(act["pre"], batch),), strict=False)
        total = loss if total is None else total + loss
    assert total is not None
    return total / len(batches)
