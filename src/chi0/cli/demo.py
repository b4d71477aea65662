"""`chi0 demo`: the whole χ0 recipe on the simulated default (see chi0.recipe)."""

from __future__ import annotations

import argparse
import dataclasses

from chi0.recipe.config import RecipeConfig
from chi0.recipe.demo import run_demo

_SCALE_FLAGS = ("task", "obs", "seed", "demo_episodes", "heuristic_episodes", "standard_episodes", "train_steps",
                "batch_size", "estimator_steps", "trials", "latency", "buffer_trials", "slip_prob", "workers")


def _run(args: argparse.Namespace) -> int:
    overrides = {k: getattr(args, k) for k in _SCALE_FLAGS if getattr(args, k) is not None}
    cfg = RecipeConfig.quick(**overrides) if args.quick else RecipeConfig(**overrides).validate()
    out = args.out or ("runs/demo-quick" if args.quick else "runs/demo")
    run_demo(out, cfg)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole χ0 recipe on the simulated benchmark and write a report")
    p.add_argument("--quick", action="store_true", help="every step at toy counts (about 3 minutes)")
    p.add_argument("--out", default=None, help="work folder, resumable (default runs/demo or runs/demo-quick)")
    defaults = RecipeConfig()
    for name in _SCALE_FLAGS:
        field = next(f for f in dataclasses.fields(RecipeConfig) if f.name == name)
        kind = type(getattr(defaults, name))
        p.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None,
                       help=f"default {getattr(defaults, name)!r}" + (f" ({field.metadata['help']})"
                                                                       if "help" in field.metadata else ""))
    p.set_defaults(handler=_run)
