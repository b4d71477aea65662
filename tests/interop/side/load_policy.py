"""Load a (merged) ACT policy folder back with LeRobot itself and run it.

    python load_policy.py POLICY_DIR DATASET

`ACTPolicy.from_pretrained` + `make_pre_post_processors(pretrained_path=...)`, then the first frame of the
dataset through preprocessor → `predict_action_chunk` → postprocessor. Prints one JSON line: the chunk's
shape and finiteness, and the statistics LeRobot's normaliser/unnormaliser steps hold.
"""

import json
import sys

import _shim  # noqa: F401  (must come first)
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors


def main() -> None:
    policy_dir, dataset = sys.argv[1], sys.argv[2]
    policy = ACTPolicy.from_pretrained(policy_dir)
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=policy_dir)
    item = LeRobotDataset("chi0/val", root=dataset)[0]
    obs = {k: item[k][None] for k in ("observation.state", "observation.environment_state")}
    with torch.no_grad():
        chunk = post(policy.predict_action_chunk(pre(obs)))
    stats = {}
    for pipeline in (pre, post):
        for step in pipeline.steps:
            if hasattr(step, "state_dict") and step.state_dict():
                stats[type(step).__name__] = {k: v.tolist() for k, v in step.state_dict().items()
                                              if k.split(".")[-1] in ("mean", "std", "min", "max", "q01", "q99")
                                              and k.rsplit(".", 1)[0] in ("observation.state", "action")}
    print(json.dumps({"shape": list(chunk.shape), "finite": bool(torch.isfinite(chunk).all()),
                      "first_action": chunk[0, 0].tolist(), "stats": stats}))


if __name__ == "__main__":
    main()
