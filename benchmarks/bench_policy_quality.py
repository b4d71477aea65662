"""Quality target of the built-in policy on the simulated default.

Collects expert demonstrations of `transfer_cube` (state observations), trains the policy
with the DEFAULT `TrainConfig` (optionally capped by a training-time budget), then runs
it synchronously with no latency: predict a chunk, execute `--execute` of its actions
(default: all of them), predict again. Prints ONE JSON line: policy success rate, the
expert's success rate on the same seeds (the baseline), their ratio, training time/steps.

    .venv/bin/python benchmarks/bench_policy_quality.py            # ~50 demos, a few minutes
    .venv/bin/python benchmarks/bench_policy_quality.py --quick    # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def rollout(policy, task: str, seed: int, execute: int | None) -> tuple[bool, int]:
    from chi0.sim import make_env

    env = make_env(task, obs="state", out_of_range="clip")
    obs, info = env.reset(seed=seed)
    steps, done = 0, False
    while not done:
        chunk = policy.predict_chunk({**obs, "task": PROMPT})
        for action in chunk[: execute or len(chunk)]:
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            done = terminated or truncated
            if done:
                break
    env.close()
    return bool(info["is_success"]), steps


def expert_rollout(task: str, seed: int) -> bool:
    from chi0.sim import make_env, make_expert

    env = make_env(task, obs="state", out_of_range="clip")
    env.reset(seed=seed)
    expert = make_expert(env)
    done, info = False, {}
    while not done:
        _, _, terminated, truncated, info = env.step(expert.act())
        done = terminated or truncated
    env.close()
    return bool(info["is_success"])


PROMPT = ""


def main() -> int:
    global PROMPT
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--max-train-s", type=float, default=None, help="optional training-time budget")
    ap.add_argument("--execute", type=int, default=None, help="actions executed per chunk (default: all)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--noise-scale", type=float, default=1.0, help="initial-noise scale of sampling")
    ap.add_argument("--out", default=None, help="keep dataset and checkpoint here")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--eval-only", action="store_true", help="reuse OUT/policy, skip collection and training")
    ap.add_argument("overrides", nargs="*", help="TrainConfig key=value overrides (default: none)")
    args = ap.parse_args()
    if args.quick:
        args.demos, args.trials, args.max_train_s = 6, 4, 20.0
    os.environ.setdefault("CHI0_NO_PROGRESS", "1")
    torch.set_num_threads(args.threads)
    from chi0.policy import load_policy
    from chi0.sim.collect import TASK_PROMPTS, CollectConfig, collect
    from chi0.train import TrainConfig, apply_overrides, train_policy

    PROMPT = TASK_PROMPTS[args.task]
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="chi0-bench-quality-"))
    data = work / "demos"
    t0 = time.perf_counter()
    if not data.exists():
        collect(data, CollectConfig(task=args.task, episodes=args.demos, seed=0, obs="state"))
    collect_s = time.perf_counter() - t0
    if args.eval_only:
        from chi0.policy.folder import TRAIN_RESULT_FILE
        from chi0.utils import read_json

        r = read_json(work / "policy" / TRAIN_RESULT_FILE)
        result = argparse.Namespace(train_time_s=r["train_time_s"], steps=r["steps"], final_loss=r["final_loss"],
                                    val_loss=r["val_loss"], samples_per_s=r["samples_per_s"],
                                    stopped_early=r["stopped_early"])
    else:
        budget = [] if args.max_train_s is None else [f"max_time_s={args.max_train_s}"]
        cfg = apply_overrides(TrainConfig(), [*args.overrides, *budget, "plot=false"])
        result = train_policy(data, work / "policy", cfg)
    policy = load_policy(work / "policy", seed=0, noise_scale=args.noise_scale)
    seeds = [10_000 + i for i in range(args.trials)]
    t1 = time.perf_counter()
    outcomes = [rollout(policy, args.task, s, args.execute) for s in seeds]
    eval_s = time.perf_counter() - t1
    expert = [expert_rollout(args.task, s) for s in seeds]
    sr = float(np.mean([o[0] for o in outcomes]))
    esr = float(np.mean(expert))
    figures = {
        "bench": "policy_quality", "task": args.task, "obs": "state", "execution": "synchronous, no latency",
        "success_rate": sr, "success_stderr": float(np.sqrt(sr * (1 - sr) / len(seeds))),
        "expert_success_rate": esr, "success_ratio_vs_expert": sr / esr if esr else None,
        "trials": len(seeds), "demos": args.demos, "train_time_s": round(result.train_time_s, 1),
        "train_steps": result.steps, "stopped_early": result.stopped_early, "final_loss": result.final_loss,
        "val_loss": result.val_loss, "samples_per_s": round(result.samples_per_s, 1), "threads": args.threads,
        "collect_s": round(collect_s, 1), "eval_s": round(eval_s, 1),
        "execute": args.execute, "noise_scale": args.noise_scale, "mean_episode_steps": float(np.mean([o[1] for o in outcomes])), "out": str(work),
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
