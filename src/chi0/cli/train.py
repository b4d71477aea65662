"""`chi0 train`: train the built-in flow-matching chunk policy on a LeRobot dataset folder."""

from __future__ import annotations

import argparse
import dataclasses

import torch

from chi0.cli.args import positive_float, positive_int, seconds
from chi0.train import TrainConfig, apply_overrides, train_policy
from chi0.train.config import DEFAULT_EPOCHS
from chi0.train.presets import PRESETS, policy_preset, preset_optim
from chi0.utils import get_logger, read_json, summary_line
from chi0.utils.cores import free_cores, usable_cores

log = get_logger(__name__)

EPILOG = """overrides are key=value pairs for chi0.train.TrainConfig fields, policy.* for PolicyConfig:
  chi0 train --dataset data/transfer_cube --out runs/p0 --epochs 30 --max-time 5m
  chi0 train --dataset data/transfer_cube --out runs/p0 steps=2000 policy.dim=128
  chi0 train --dataset data/adv --out runs/p1 advantage=on policy.indicator_dropout=0.3
  chi0 train --dataset data/cube --out runs/p2 policy.train_rtc_max_delay=8 ema_decay=0.999
multi-process / GPU: accelerate launch --num_processes 2 -m chi0 train --dataset ... --out ...
"""


def _run(args: argparse.Namespace) -> int:
    threads = args.threads or free_cores()
    torch.set_num_threads(threads)  # the free cores, not all of them: oversubscribed torch runs ~10x slower
    config = TrainConfig.from_json(read_json(args.config)) if args.config else TrainConfig()
    if args.preset:  # its architecture and the batch size / lr it was tuned with (--batch-size, --lr win)
        optim = preset_optim(args.preset)
        config = dataclasses.replace(config, policy=policy_preset(args.preset, config.policy),
                                     batch_size=optim.batch_size, lr=optim.lr)
    overrides = list(args.overrides)
    for flag, key in ((args.steps, "steps"), (args.epochs, "epochs"), (args.max_time, "max_time_s"),
                      (args.batch_size, "batch_size"), (args.lr, "lr")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    if args.resume:
        overrides.append("resume=true")
    if args.bf16:
        overrides.append("mixed_precision=bf16")
    config = apply_overrides(config, overrides)
    log.info("train: %d torch thread(s) on %d usable core(s)", threads, usable_cores())
    result = train_policy(args.dataset, args.out, config)
    if result.stopped_early:
        log.warning("train: stopped by --max-time at step %d of %s", result.steps, result.result_path)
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
    p.add_argument("--steps", type=positive_int, help="optimiser steps (default: sized from --epochs)")
    p.add_argument("--epochs", type=positive_float, help=f"passes over the training items when --steps is not "
                                                         f"given (default {DEFAULT_EPOCHS:g})")
    p.add_argument("--max-time", type=seconds, metavar="DURATION",
                   help="time budget (90s, 20m, 1.5h): the schedule ends and training stops by then")
    p.add_argument("--preset", choices=sorted(PRESETS), help="named policy architecture (default: 'default'; "
                                                            "'transformer50' is the pre-2026-12-22 one)")
    p.add_argument("--threads", type=positive_int, help="torch threads (default: the cores free right now)")
    p.add_argument("--batch-size", type=positive_int)
    p.add_argument("--lr", type=positive_float)
    p.add_argument("--resume", action="store_true", help="continue from OUT/training_state")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="TrainConfig / policy.* overrides")
    p.set_defaults(handler=_run)
