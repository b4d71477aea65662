"""`chi0 advantage`: annotate stages, train estimators, label datasets, evaluate and compare variants."""

from __future__ import annotations

import argparse
from pathlib import Path

from chi0.advantage import (
    AdvantageTrainConfig,
    annotate_dataset,
    compare_estimators,
    label_dataset,
    synthetic_episodes,
    train_estimator,
)
from chi0.advantage.evaluate import evaluate_many
from chi0.advantage.metrics import DEFAULT_SFR_DELTA
from chi0.cli.augment import add_format_arg
from chi0.utils import summary_line


def parse_episodes(text: str | None) -> list[int] | None:
    """'0:40' (half-open range), '1,2,5' or a mix '0:10,15' -> sorted episode indices; None passes through."""
    if text is None:
        return None
    out: set[int] = set()
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            if ":" in part:
                lo, hi = part.split(":", 1)
                out.update(range(int(lo), int(hi)))
            else:
                out.add(int(part))
        except ValueError:
            raise ValueError(f"--episodes: {part!r} is not an index or a lo:hi range") from None
    return sorted(out)


def _train_config(args: argparse.Namespace, variant: str):
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    cams = tuple(c for c in (args.cameras or "").split(",") if c)
    return AdvantageTrainConfig(variant=variant, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                                seed=args.seed, hidden_dim=args.hidden_dim, max_delta=args.max_delta,
                                camera_keys=cams, use_shared_trainer=not args.plain_loop,
                                image_encoder="backbone" if getattr(args, "backbone", None) else "cnn",
                                backbone_path=getattr(args, "backbone", None))


def _annotate(args: argparse.Namespace) -> int:
    res = annotate_dataset(args.dataset, args.boundaries, args.out, num_stages=args.num_stages, unit=args.unit,
                           in_place=args.in_place, overwrite=args.overwrite)
    print(summary_line("advantage.annotate", out=res["out"], stages=res["num_stages"], episodes=res["episodes"],
                       frames=res["frames"]))
    return 0


def _train(args: argparse.Namespace) -> int:
    _, res = train_estimator(args.dataset, args.out, _train_config(args, args.variant),
                             episodes=parse_episodes(args.episodes))
    print(summary_line("advantage.train", variant=res["variant"], steps=res.get("steps"),
                       loss=res.get("final_loss"), wall_s=res["train_wall_s"], out=args.out))
    return 0


def _label(args: argparse.Namespace) -> int:
    res = label_dataset(args.dataset, args.estimator, args.out, interval=args.interval, top=args.top,
                        per_stage=args.per_stage, in_place=args.in_place, overwrite=args.overwrite,
                        batch_size=args.batch_size, device=args.device, format=args.format)
    print(summary_line("advantage.label", out=res["out"], frames=res["frames"],
                       positive=res["positive_fraction"], frames_per_s=res["frames_per_s"]))
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    res = evaluate_many(args.dataset, args.estimator, args.out, episodes=parse_episodes(args.episodes),
                        interval=args.interval, top=args.top, per_stage=args.per_stage, delta=args.delta,
                        max_plots=args.plots, group=args.group)
    print(Path(args.out, "evaluation.md").read_text(encoding="utf-8"))
    print(summary_line("advantage.evaluate", estimators=len(res["rows"]), out=args.out))
    return 0


def _compare(args: argparse.Namespace) -> int:
    seeds = [int(s) for s in args.seeds.split(",") if s]
    variants = [v for v in args.variants.split(",") if v]
    if args.dataset == "synthetic":
        train, _ = synthetic_episodes(args.synthetic_episodes, seed=1000)
        held, _ = synthetic_episodes(max(2, args.synthetic_episodes // 4), seed=2000)
        res = compare_estimators(train, held, out_dir=args.out, variants=variants, seeds=seeds,
                                 config=_train_config(args, "stage"), interval=args.interval, top=args.top,
                                 per_stage=args.per_stage, delta=args.delta, max_plots=args.plots)
    else:
        held_eps = parse_episodes(args.heldout_episodes)
        if held_eps is None:
            raise ValueError("--heldout-episodes is required with a dataset (e.g. 40:50)")
        res = compare_estimators(args.dataset, None, out_dir=args.out, variants=variants, seeds=seeds,
                                 config=_train_config(args, "stage"), train_episodes=parse_episodes(args.episodes),
                                 heldout_episodes=held_eps, interval=args.interval, top=args.top,
                                 per_stage=args.per_stage, delta=args.delta, max_plots=args.plots)
    print(Path(args.out, "comparison.md").read_text(encoding="utf-8"))
    print(summary_line("advantage.compare", variants=len(variants), seeds=len(seeds), wall_s=res["wall_s"]))
    return 0


def _add_train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=2000,
                   help="optimiser steps, the same for every variant (default: %(default)s)")
    p.add_argument("--batch-size", type=int, default=128, help="(default: %(default)s)")
    p.add_argument("--lr", type=float, default=1e-3, help="learning rate (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="(default: %(default)s)")
    p.add_argument("--hidden-dim", type=int, default=256, help="(default: %(default)s)")
    p.add_argument("--max-delta", type=int, default=100,
                   help="largest span of the near pairs in frames (default: %(default)s)")
    p.add_argument("--cameras", default="", help="comma-separated camera keys to encode (default: state only)")
    p.add_argument("--backbone", default=None, metavar="DIR",
                   help="encode cameras with this pretrained backbone folder (frozen) instead of the small CNN")
    p.add_argument("--plain-loop", action="store_true", help="use the built-in loop, not chi0.train.fit")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (1 is fastest for small estimators on a busy machine)")


def _add_label_args(p: argparse.ArgumentParser, *, metrics: bool = True) -> None:
    p.add_argument("--interval", type=int, default=50, help="Δ in frames (the chunk length)")
    p.add_argument("--top", type=float, default=0.3, help="fraction ε labelled positive, in (0, 1)")
    p.add_argument("--per-stage", action="store_true", help="take the top ε within each stage")
    if metrics:
        p.add_argument("--delta", type=float, default=DEFAULT_SFR_DELTA, help="SFR threshold δ")
        p.add_argument("--plots", type=int, default=3, help="episodes to plot per estimator")


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser("advantage", help="Stage Advantage: annotate stages, train estimators, label, evaluate")
    cmds = group.add_subparsers(dest="advantage_command", metavar="COMMAND")
    group.set_defaults(handler=lambda a: (group.print_help(), 0)[1])

    p = cmds.add_parser("annotate", help="add stage_index / stage_progress_gt / progress_gt from a boundaries file")
    p.add_argument("dataset")
    p.add_argument("--boundaries", required=True, help="CSV or JSON: the first frame (or second) of stages 1..S-1")
    p.add_argument("--num-stages", type=int, default=None, help="S (default: from the file)")
    p.add_argument("--unit", choices=("frames", "seconds"), default=None, help="boundary unit (default frames)")
    p.add_argument("--out", default=None, help="new dataset folder")
    p.add_argument("--in-place", action="store_true", help="replace DATASET instead of writing --out")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(handler=_annotate)

    p = cmds.add_parser("train", help="train an advantage estimator (stage | direct | value)")
    p.add_argument("dataset")
    p.add_argument("--variant", choices=("stage", "direct", "value"), default="stage")
    p.add_argument("--out", required=True, help="estimator folder (config.json + model.safetensors)")
    p.add_argument("--episodes", default=None, help="training episodes, e.g. 0:40 (default all)")
    _add_train_args(p)
    p.set_defaults(handler=_train)

    p = cmds.add_parser("label", help="write advantage / advantage_indicator columns and prompt variants")
    p.add_argument("dataset")
    p.add_argument("--estimator", required=True, help="estimator folder")
    p.add_argument("--out", default=None, help="new dataset folder")
    p.add_argument("--in-place", action="store_true", help="replace DATASET instead of writing --out")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--batch-size", type=int, default=1024)
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    add_format_arg(p)
    _add_label_args(p, metrics=False)
    p.set_defaults(handler=_label)

    p = cmds.add_parser("evaluate", help="MSTD, SFR and fidelity of estimators on held-out episodes")
    p.add_argument("dataset")
    p.add_argument("--estimator", required=True, nargs="+", help="one or more estimator folders")
    p.add_argument("--episodes", default=None, help="held-out episodes, e.g. 40:50 (default all)")
    p.add_argument("--out", required=True, help="folder for evaluation.json, evaluation.md and plots")
    p.add_argument("--group", action="store_true", help="one row per variant (mean ± sem over its estimators)")
    _add_label_args(p)
    p.set_defaults(handler=_evaluate)

    p = cmds.add_parser("compare", help="train stage/direct/value with one budget for several seeds and compare")
    p.add_argument("dataset", help="dataset root, or 'synthetic' for built-in synthetic episodes")
    p.add_argument("--out", required=True)
    p.add_argument("--episodes", default=None, help="training episodes (default: all but the held-out ones)")
    p.add_argument("--heldout-episodes", default=None, help="held-out episodes, e.g. 40:50")
    p.add_argument("--variants", default="stage,direct,value")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--synthetic-episodes", type=int, default=24)
    _add_train_args(p)
    _add_label_args(p)
    p.set_defaults(handler=_compare)
