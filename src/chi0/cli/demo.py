"""`chi0 demo`: the whole χ0 recipe on the simulated default (see chi0.recipe)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from chi0.cli.args import add_backend_args, backend_args, image_size, positive_int, seconds
from chi0.recipe.config import PROFILES, RecipeConfig, profile_config
from chi0.recipe.demo import run_demo
from chi0.recipe.media import CLIP_SIZE, EXAMPLE_KINDS, render_examples
from chi0.recipe.publish import publish_results, publish_section
from chi0.utils import read_json, summary_line

_SCALE_FLAGS = ("task", "obs", "seed", "operators", "demo_episodes", "heuristic_episodes", "standard_episodes", "train_steps", "fine_tune_lr",
                "pretrain_steps", "batch_size", "estimator_steps", "trials", "latency", "buffer_trials", "dagger_trials", "slip_prob", "workers")


def _run(args: argparse.Namespace) -> int:
    overrides = {k: getattr(args, k) for k in _SCALE_FLAGS if getattr(args, k) is not None}
    if overrides.get("operators") in ("none", "expert"):
        overrides["operators"] = None  # the flawless scripted expert demonstrates
    if args.seeds is not None:
        overrides["seeds"] = parse_seeds(args.seeds)
    if args.max_train_time is not None:
        overrides["max_train_time_s"] = args.max_train_time
    overrides.update(backend_args(args))
    profile = "quick" if args.quick else args.profile
    cfg = profile_config(profile, **overrides)
    out = args.out or ("runs/demo" if profile == "default" else f"runs/demo-{profile}")
    try:
        run_demo(out, cfg)
    except (ConnectionError, ImportError) as exc:  # unreachable Ray address, Ray not installed
        print(f"chi0: error: {exc}", file=sys.stderr)
        return 1
    return 0


def _media(args: argparse.Namespace) -> int:
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    result = render_examples(args.run, args.media_out, per_variant=kinds, fmt=args.format, size=args.size,
                             every=args.every)
    for ex in result["examples"]:
        where = ex["path"] or "no such trial in the records"
        flag = "" if ex["matches"] in (True, None) else "  (re-run differs from its record!)"
        print(f"  {ex['variant']:14s} {ex['kind']:8s} seed {ex['seed']}: {where}{flag}")
    print(result["summary"])
    return 0


def _publish(args: argparse.Namespace) -> int:
    media = read_json(Path(args.media) / "media.json") if args.media else None
    notes = Path(args.notes).read_text() if args.notes else None
    if args.section:
        if media:
            raise ValueError("--media: a section carries its run's headline only (publish clips with the main run)")
        page = publish_section(args.run, args.page, name=args.section, title=args.title or args.section,
                               command=args.command, notes=notes)
    else:
        page = publish_results(args.run, args.page, command=args.command, media=media, notes=notes)
    print(summary_line("demo publish", run=args.run, page=str(page), media=bool(media), section=args.section))
    return 0


def parse_seeds(text: str) -> tuple[int, ...]:
    """`--seeds 0,1,2` -> (0, 1, 2); anything else fails naming the flag (duplicates: RecipeConfig)."""
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ValueError(f"--seeds {text!r}: expected comma-separated integers, e.g. 0,1,2") from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole χ0 recipe on the simulated benchmark and write a report")
    p.add_argument("--quick", action="store_true", help="every step at toy counts (about 3 minutes)")
    p.add_argument("--profile", default="default", metavar="NAME",
                   help=f"recipe size: {', '.join(PROFILES)} (default: default; --quick = --profile quick)")
    p.add_argument("--out", default=None, help="work folder, resumable (default runs/demo or runs/demo-<profile>)")
    p.add_argument("--seeds", default=None, metavar="S,S,...",
                   help="training seeds: the recipe runs once per seed and the claims pool them (e.g. 0,1,2)")
    add_backend_args(p, "trainings and trial shards")
    p.add_argument("--max-train-time", type=seconds, default=None, metavar="DURATION",
                   help="a time budget for every training (90s, 5m): its schedule ends and it stops by then")
    defaults = RecipeConfig()
    for name in _SCALE_FLAGS:
        field = next(f for f in dataclasses.fields(RecipeConfig) if f.name == name)
        kind = type(getattr(defaults, name))
        p.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None,
                       help=f"default {getattr(defaults, name)!r}" + (f" ({field.metadata['help']})"
                                                                       if "help" in field.metadata else ""))
    p.set_defaults(handler=_run)
    sub_demo = p.add_subparsers(dest="demo_command", metavar="[media|publish]")
    m = sub_demo.add_parser("media", help="GIFs of one success and one failure per grid variant of a finished run")
    m.add_argument("run", help="a finished chi0 demo folder (e.g. runs/demo)")
    m.add_argument("--out", dest="media_out", metavar="DIR", required=True, help="folder for the clips and media.json")
    m.add_argument("--kinds", default=",".join(EXAMPLE_KINDS), help="examples per variant (default %(default)s)")
    m.add_argument("--format", default="gif", choices=("gif", "mp4"))
    m.add_argument("--size", type=image_size, default=CLIP_SIZE, help=f"HxW frames (default {CLIP_SIZE[0]}x{CLIP_SIZE[1]})")
    m.add_argument("--every", type=positive_int, default=4, help="film every N-th control tick (default 4)")
    m.set_defaults(handler=_media)
    pub = sub_demo.add_parser("publish", help="a committable results page from a finished run (figures beside it)")
    pub.add_argument("run", help="a finished chi0 demo folder (e.g. runs/demo-paper)")
    pub.add_argument("--out", dest="page", required=True, metavar="PAGE.md", help="the page to write (docs/results.md)")
    pub.add_argument("--command", required=True, help="the exact command that made the run, quoted on the page")
    pub.add_argument("--media", default=None, metavar="DIR", help="a `chi0 demo media` folder to embed")
    pub.add_argument("--notes", default=None, metavar="FILE.md", help="hand-written analysis to put above the tables")
    pub.add_argument("--section", default=None, metavar="NAME",
                     help="add this run's headline (verdicts, ablation grid) to an existing page as section NAME, "
                          "replacing an earlier one of that name (e.g. the towel profile beside the paper run)")
    pub.add_argument("--title", default=None, help="the section's heading (default: NAME)")
    pub.set_defaults(handler=_publish)
