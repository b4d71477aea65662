"""`chi0 demo`: the whole χ0 recipe on the simulated default (see chi0.recipe)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from chi0.recipe.config import BACKENDS, PROFILES, RecipeConfig, profile_config
from chi0.recipe.demo import run_demo

_SCALE_FLAGS = ("task", "obs", "seed", "operators", "demo_episodes", "heuristic_episodes", "standard_episodes", "train_steps",
                "batch_size", "estimator_steps", "trials", "latency", "buffer_trials", "slip_prob", "workers")


def _run(args: argparse.Namespace) -> int:
    overrides = {k: getattr(args, k) for k in _SCALE_FLAGS if getattr(args, k) is not None}
    if overrides.get("operators") in ("none", "expert"):
        overrides["operators"] = None  # the flawless scripted expert demonstrates
    if args.seeds is not None:
        overrides["seeds"] = parse_seeds(args.seeds)
    overrides.update(backend=args.backend, address=args.address)
    profile = "quick" if args.quick else args.profile
    cfg = profile_config(profile, **overrides)
    out = args.out or ("runs/demo" if profile == "default" else f"runs/demo-{profile}")
    try:
        run_demo(out, cfg)
    except (ConnectionError, ImportError) as exc:  # unreachable Ray address, Ray not installed
        print(f"chi0: error: {exc}", file=sys.stderr)
        return 1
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
    p.add_argument("--backend", default="local", choices=BACKENDS,
                   help="where trainings and trial shards run (ray: pip install 'chi0[ray]')")
    p.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="Ray cluster to join (--backend ray); default: a local Ray instance")
    defaults = RecipeConfig()
    for name in _SCALE_FLAGS:
        field = next(f for f in dataclasses.fields(RecipeConfig) if f.name == name)
        kind = type(getattr(defaults, name))
        p.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None,
                       help=f"default {getattr(defaults, name)!r}" + (f" ({field.metadata['help']})"
                                                                       if "help" in field.metadata else ""))
    p.set_defaults(handler=_run)
