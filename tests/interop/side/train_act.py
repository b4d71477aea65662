"""Train a tiny LeRobot ACT policy on a (chi0-written) dataset with LeRobot's own dataset and processors.

    python train_act.py DATASET OUT [--steps N] [--seed S]

Same architecture as the shared `act_tiny` fixture (dim 32, chunk 10, no vision backbone; inputs
observation.state + observation.environment_state). The init is `torch.manual_seed(seed)` before
`ACTPolicy(cfg)`, so candidates trained with one seed on different data share their starting point (and
so a basin, which is what makes merging them meaningful). Normalisation statistics are the dataset's own
`meta/stats.json` as LeRobot reads it, so candidates trained on different data carry different stats.
Prints one JSON line: the last training losses.
"""

import argparse
import json

import _shim  # noqa: F401  (must come first)
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors

CHUNK = 10


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("out")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    probe = LeRobotDataset("chi0/train", root=args.dataset)
    fps = probe.meta.fps
    ds = LeRobotDataset("chi0/train", root=args.dataset, delta_timestamps={"action": [i / fps for i in range(CHUNK)]})
    sdim = ds.meta.features["observation.state"]["shape"][0]
    edim = ds.meta.features["observation.environment_state"]["shape"][0]
    adim = ds.meta.features["action"]["shape"][0]
    cfg = ACTConfig(input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(sdim,)),
                                    "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(edim,))},
                    output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(adim,))},
                    device="cpu", dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
                    n_decoder_layers=1, chunk_size=CHUNK, n_action_steps=CHUNK, use_vae=False,
                    pretrained_backbone_weights=None)
    torch.manual_seed(args.seed)
    policy = ACTPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True, num_workers=0,
                                         generator=torch.Generator().manual_seed(args.seed))
    losses = []
    policy.train()
    step = 0
    while step < args.steps:
        for batch in loader:
            pad = batch["action_is_pad"]
            b = pre(batch)
            b["action_is_pad"] = pad
            loss, _ = policy.forward(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
            if step >= args.steps:
                break
    policy.save_pretrained(args.out)
    pre.save_pretrained(args.out)
    post.save_pretrained(args.out)
    print(json.dumps({"out": args.out, "steps": step, "first_loss": losses[0], "last_loss": losses[-1]}))


if __name__ == "__main__":
    main()
