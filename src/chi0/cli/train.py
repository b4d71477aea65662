"""`chi0 train`: train the built-in flow-matching chunk policy on a LeRobot dataset folder."""

from __future__ import annotations

import argparse

from chi0.cli.args import positive_float, positive_int
from chi0.train import TrainConfig, apply_overrides, train_policy
from chi0.utils import read_json, summary_line

EPILOG = """overrides are key=value pairs for chi0.train.TrainConfig fields, policy.* for PolicyConfig:
  chi0 train --dataset data/transfer_cube --out runs/p0 steps=2000 policy.dim=128
  chi0 train --dataset data/adv --out runs/p1 advantage=on policy.indicator_dropout=0.3
  chi0 train --dataset data/cube --out runs/p2 policy.train_rtc_max_delay=8 ema_decay=0.999
multi-process / GPU: accelerate launch --num_processes 2 -m chi0 train --dataset ... --out ...
"""


def _run(args: argparse.Namespace) -> int:
    config = TrainConfig.from_json(read_json(args.config)) if args.config else TrainConfig()
    overrides = list(args.overrides)
    for flag, key in ((args.steps, "steps"), (args.batch_size, "batch_size"), (args.lr, "lr")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    if args.resume:
        overrides.append("resume=true")
    if args.bf16:
        overrides.append("mixed_precision=bf16")
    config = apply_overrides(config, overrides)
    result = train_policy(args.dataset, args.out, config)
    print(summary_line("train", steps=result.steps, final_loss=result.final_loss,
                       val_loss=result.val_loss if result.val_loss is not None else "n/a",
                       train_time_s=result.train_time_s, samples_per_s=result.samples_per_s,
                       checkpoint=str(result.checkpoint)))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the flow-matching chunk policy on a dataset",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, help="LeRobot dataset folder (v3.0 or v2.1)")
    p.add_argument("--out", required=True, help="output folder: becomes a checkpoint load_policy() can serve")
    p.add_argument("--config", help="TrainConfig as JSON (e.g. a previous run's train_result.json 'config')")
    p.add_argument("--steps", type=positive_int)
    p.add_argument("--batch-size", type=positive_int)
    p.add_argument("--lr", type=positive_float)
    p.add_argument("--resume", action="store_true", help="continue from OUT/training_state")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="TrainConfig / policy.* overrides")
    p.set_defaults(handler=_run)
