"""`chi0 merge` (merge candidates) and `chi0 model-arithmetic` (the whole pillar as one job)."""

from __future__ import annotations

import argparse
import json
import signal

from chi0.arithmetic.api import ALL_STRATEGIES, MergeConfig, run_merge
from chi0.arithmetic.workflow import WorkflowConfig, run_model_arithmetic
from chi0.cli.args import byte_size, positive_int


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "merge", help="merge candidate checkpoints: θ = Σ αᵢθᵢ with α chosen by a strategy",
        description="Merge checkpoints (chi0, LeRobot policy folders, plain safetensors, openpi JAX step folders "
                    "with an orbax params/) streaming tensor by "
                    "tensor. Strategies that need losses use --val, scored by chi0's own loss (chi0 checkpoints) or, "
                    "for any format, by --loss MODULE:FUNCTION (LeRobot ACT: chi0.arithmetic.lerobot_act:act_loss; "
                    "openpi JAX: fn(params, batches, context) -> jax scalar). "
                    "Writes the merged "
                    "checkpoint, merge_report.json and merge_report.png to --out.")
    p.add_argument("--candidates", nargs="+", required=True, metavar="CKPT", help="candidate checkpoints")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--strategy", nargs="+", default=["average"], metavar="NAME",
                   help=f"one or more of {', '.join(ALL_STRATEGIES)}, or 'all' (default: average)")
    p.add_argument("--val", default=None, metavar="DATASET", help="validation dataset (LeRobot format)")
    p.add_argument("--loss", default=None, metavar="MODULE:FUNCTION",
                   help="validation loss of any format: fn(state, batches, context) -> float "
                        "(e.g. chi0.arithmetic.lerobot_act:act_loss; openpi JAX checkpoints: "
                        "fn(params, batches, context) -> jax scalar; docs/arithmetic.md)")
    p.add_argument("--chunk-length", type=int, default=None,
                   help="action chunk of the validation batches (default: the checkpoint's config; "
                        "openpi JAX checkpoints: your config's action_horizon, required)")
    p.add_argument("--weights", nargs="+", type=float, default=None, help="weights for manual/task_arithmetic/ties")
    p.add_argument("--base", default=None, help="base checkpoint for task_arithmetic / ties")
    p.add_argument("--scale", type=float, default=1.0, help="λ for task_arithmetic / ties (default 1)")
    p.add_argument("--density", type=float, default=0.2, help="fraction kept by ties (default 0.2)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--num-batches", type=int, default=8, help="fixed validation batches (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed of the validation batches, noise and time")
    p.add_argument("--iterations", type=int, default=50, help="gradient-descent iterations (default 50)")
    p.add_argument("--lr", type=float, default=0.05, help="gradient-descent learning rate (default 0.05)")
    p.add_argument("--max-shard-size", type=byte_size, default=None, metavar="SIZE",
                   help="re-shard the output (e.g. 2GB); default keeps the first candidate's sharding")
    p.add_argument("--accumulate", choices=("float64", "float32"), default=None,
                   help="accumulation dtype of the weighted sum (default float64, as the reference)")
    p.add_argument("--orbax-chunk-size", type=byte_size, default=None, metavar="SIZE",
                   help="openpi JAX checkpoints: bytes of one output chunk, the unit of streaming (default 16MB)")
    p.add_argument("--workers", type=positive_int, default=None, help="merge threads (default: one per CPU core)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(handler=_merge)

    w = subparsers.add_parser(
        "model-arithmetic", help="the Model Arithmetic pillar: split, train candidates, merge, compare",
        description="Split a dataset into n subsets, train one candidate per subset and a full-data baseline, "
                    "merge with every strategy, score on in-domain and OOD validation (and in sim).")
    w.add_argument("--dataset", required=True, help="training dataset (LeRobot format)")
    w.add_argument("--out", required=True, help="output folder")
    w.add_argument("--subsets", type=int, default=4, help="number of subsets/candidates (default 4)")
    w.add_argument("--seed", type=int, default=42, help="subset split seed (reference: 42)")
    w.add_argument("--val-episodes", type=int, default=2, help="held-out in-domain validation episodes")
    w.add_argument("--ood-val", default=None, metavar="DATASET", help="OOD validation dataset (e.g. DAgger data)")
    w.add_argument("--strategy", nargs="+", default=["all"], metavar="NAME",
                   help=f"one or more of {', '.join(s for s in ALL_STRATEGIES if s not in ('task_arithmetic', 'ties'))}"
                        ", or 'all' (default: all but manual)")
    w.add_argument("--steps", type=int, default=None, help="training steps per model (trainer default if unset)")
    w.add_argument("--train-config", default=None, metavar="JSON", help="TrainConfig fields as a JSON object")
    w.add_argument("--sim-task", default=None, help="also evaluate in sim on this task (e.g. transfer_cube)")
    w.add_argument("--sim-episodes", type=int, default=10)
    w.add_argument("--sim-max-steps", type=int, default=None, help="control steps per sim trial (task default)")
    w.add_argument("--no-full-baseline", action="store_true", help="skip the full-data baseline")
    w.add_argument("--overwrite", action="store_true")
    w.set_defaults(handler=_workflow)


def _strategies(names: list[str]) -> list[str]:
    if names == ["all"]:
        return [s for s in ALL_STRATEGIES if s not in ("manual", "task_arithmetic", "ties")]
    return names


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    # A `kill` (SIGTERM) ends the merge like Ctrl-C: the exception unwinds through the atomic output folder,
    # which deletes its temporary sibling, so nothing partial (and nothing of model size) is left behind.
    raise SystemExit(128 + signum)


def _merge(args: argparse.Namespace) -> int:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    cfg = MergeConfig(strategies=_strategies(args.strategy), weights=args.weights, base=args.base,
                      scale=args.scale, density=args.density, batch_size=args.batch_size,
                      num_batches=args.num_batches, seed=args.seed, gd_iterations=args.iterations,
                      gd_lr=args.lr, max_shard_bytes=args.max_shard_size, workers=args.workers,
                      overwrite=args.overwrite, loss=args.loss, chunk_length=args.chunk_length,
                      **({"accumulate": args.accumulate} if args.accumulate else {}),
                      **({"orbax_chunk_bytes": args.orbax_chunk_size} if args.orbax_chunk_size else {}))
    run_merge(args.candidates, args.out, cfg, val=args.val)
    return 0


def _workflow(args: argparse.Namespace) -> int:
    train_overrides = json.loads(args.train_config) if args.train_config else {}
    if args.steps is not None:
        train_overrides["steps"] = args.steps
    cfg = WorkflowConfig(n_subsets=args.subsets, seed=args.seed, val_episodes=args.val_episodes,
                         strategies=_strategies(args.strategy), train_overrides=train_overrides,
                         sim_task=args.sim_task, sim_episodes=args.sim_episodes, sim_max_steps=args.sim_max_steps,
                         full_baseline=not args.no_full_baseline, overwrite=args.overwrite)
    eval_fn = None
    if cfg.sim_task:
        # Imported here: the simulator (MuJoCo) is an optional extra, and `chi0 merge` must keep working in an
        # install without it (e.g. LeRobot's side venv, where the ACT loss hook runs).
        from chi0.recipe.parts import sim_eval_fn

        eval_fn = sim_eval_fn(cfg.sim_task, trials=cfg.sim_episodes, seed=cfg.sim_seed, buffer=cfg.sim_buffer,
                              latency=cfg.sim_latency, max_steps=cfg.sim_max_steps)
    run_model_arithmetic(args.dataset, args.out, cfg, ood_val=args.ood_val, eval_fn=eval_fn)
    return 0
