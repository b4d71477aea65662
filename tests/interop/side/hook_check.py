"""Score a LeRobot-written ACT fixture with chi0's loss hook and compare with the loss LeRobot recorded.

    python hook_check.py ACT_FIXTURE_DIR

Uses the fixture's `expected_output.safetensors` (inputs, target chunk and `loss.l1_eval_mode` computed by
LeRobot 0.4.4 itself). Prints one JSON line: the hook's loss (twice, and with gradients) and LeRobot's.
"""

import json
import sys
from pathlib import Path

import _shim  # noqa: F401  (must come first)
import torch
from safetensors.torch import load_file

from chi0.arithmetic.lerobot_act import act_loss
from chi0.arithmetic.loss_hook import LossContext
from chi0.arithmetic.validation import load_candidate_state


def main() -> None:
    root = Path(sys.argv[1])
    ref = load_file(str(root / "expected_output.safetensors"))
    batch = {"observation.state": ref["input.observation.state"],
             "observation.environment_state": ref["input.observation.environment_state"],
             "action": ref["loss.target_action"], "action_is_pad": torch.zeros(2, 10, dtype=torch.bool)}
    state = {k: v.clone() for k, v in load_candidate_state(root).items()}
    ctx = LossContext(root, "lerobot", [0], [None], [None], 0, {})
    with torch.no_grad():
        first, second = float(act_loss(state, [batch], ctx)), float(act_loss(state, [batch], ctx))
    leaves = {k: (v.requires_grad_(True) if v.is_floating_point() and not k.startswith("@stats/") else v)
              for k, v in state.items()}
    out = act_loss(leaves, [batch], ctx)
    out.backward()
    grads = sum(int(v.grad is not None and bool(v.grad.abs().sum() > 0)) for v in leaves.values()
                if isinstance(v, torch.Tensor) and v.requires_grad)
    print(json.dumps({"hook": first, "again": second, "with_grad": float(out.detach()), "tensors_with_grad": grads,
                      "lerobot": float(ref["loss.l1_eval_mode"][0])}))


if __name__ == "__main__":
    main()
