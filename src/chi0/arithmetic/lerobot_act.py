"""Loss hook for LeRobot policies: `chi0 merge --loss chi0.arithmetic.lerobot_act:act_loss`.

Written and tested for ACT; `lerobot_loss` (the same function) loads whichever policy class the folder's
`config.json` `type` names, so other LeRobot policies whose `forward(batch)` returns `(loss, info)` work
the same way.

Runs where `lerobot` (0.4.x) is importable — e.g. chi0 installed in your LeRobot environment, or the side
venv `make lerobot-venv` builds (`PYTHONPATH=src .venv-lerobot/bin/python -m chi0 merge ...`). The policy
and its preprocessor are loaded once from the first candidate; each call then

1. loads the state's mixed normaliser statistics (`@stats/<processor state file>/<key>`) into the
   preprocessor's normaliser step, so a mix is validated with the statistics its merged folder will carry;
2. normalises each fixed batch with that preprocessor (LeRobot's own code);
3. returns the policy's own training loss (ACT: L1 on the un-padded chunk, + KL·weight with the VAE) in
   eval mode (no dropout), computed with `torch.func.functional_call` on the state's tensors — so it is
   differentiable in them and the gradient-descent strategies work too.

Fixed noise: each batch is scored under a forked torch RNG seeded with `context.seed + 1000·batch index`,
so whatever noise a policy draws inside its loss (diffusion/flow timesteps and noise) is the same draw for
every candidate and every mix. ACT's loss is deterministic in eval mode anyway.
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
from chi0.keys import ACTION_PAD_KEY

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
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    kind = json.loads((checkpoint / "config.json").read_text(encoding="utf-8")).get("type", "act")
    policy = get_policy_class(kind).from_pretrained(str(checkpoint))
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
    out[ACTION_PAD_KEY] = batch[ACTION_PAD_KEY]
    return out


def lerobot_loss(state: dict[str, torch.Tensor], batches: list[dict[str, Any]], context: LossContext
                 ) -> torch.Tensor:
    """Mean training loss of the LeRobot policy `state` (weights + mixed statistics) over `batches`."""
    if "lerobot" not in context.cache:
        context.cache["lerobot"] = _load(Path(context.checkpoint))
    act = context.cache["lerobot"]
    weights, stats = context.split(state)
    for fname, tensors in stats.items():
        step = act["steps"].get(fname)
        if step is not None:  # postprocessor stats do not enter the training loss
            step.load_state_dict({k: t.detach() for k, t in tensors.items()})
    policy = act["policy"]
    total = None
    for index, batch in zip(context.batch_indices, batches):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(context.seed + 1000 * int(index))  # the same internal noise for every state
            loss, _info = torch.func.functional_call(policy, weights, (_normalised(act["pre"], batch),),
                                                     strict=False)
        total = loss if total is None else total + loss
    assert total is not None
    return total / len(batches)


act_loss = lerobot_loss  # the name the docs use for ACT
