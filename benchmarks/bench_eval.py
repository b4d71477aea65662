"""Benchmark of simulated trials: trials/s batched (`chi0.eval.batched`) vs one trial at a time.
Prints ONE JSON line.

Both runners evaluate the same policy (the recipe's default `PolicyConfig`, untrained weights
seeded 0: speed depends on the architecture, not on the weights) with the same settings (the
recipe's evaluation: smoothing buffer, injected delay 8 ticks, a request every 10 ticks, state
observations, the task's episode limit) in this process. Rounds interleave the two runners, so a
machine shared with other work slows both alike; `speedup` is the ratio of total trials/s (wall
clock), `speedup_cpu_time` the same ratio in this process's CPU time (what contention from other
processes does not inflate; with one torch thread the two agree on an idle machine).
The records of the trials both runners ran (the first `--sequential-trials` seeds) are compared
too, and `same_records` says whether they are identical.

    .venv/bin/python benchmarks/bench_eval.py                          # 3 rounds, 32 batched + 4 sequential trials each
    .venv/bin/python benchmarks/bench_eval.py --rounds 1 --batch 16 --request-every 0   # back-to-back requests
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np


def _policy(seed: int):
    import torch

    from chi0.policy import FlowMatchingPolicy, PolicyConfig
    from chi0.policy.adapter import FlowPolicyAdapter

    torch.manual_seed(seed)
    ones = np.ones(14, np.float32)
    stats = {key: {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones, "q01": -ones, "q99": ones}
             for key in ("observation.state", "action")}
    return FlowPolicyAdapter(FlowMatchingPolicy(PolicyConfig(), stats=stats), seed=seed)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--buffer", default="smoothing")
    ap.add_argument("--latency", type=int, default=8)
    ap.add_argument("--request-every", type=int, default=10, help="0: back-to-back requests")
    ap.add_argument("--batch", type=int, default=32, help="batched trials per round (= environments in lockstep)")
    ap.add_argument("--sequential-trials", type=int, default=4, help="one-at-a-time trials per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: small models run fastest on one thread; 2 oversubscribe a shared 2-core box)")
    args = ap.parse_args(argv)

    os.environ.setdefault("CHI0_NO_PROGRESS", "1")
    import torch

    from chi0.eval.records import read_records
    from chi0.eval.sim import SimTrialConfig, run_sim_trials

    torch.set_num_threads(args.threads)
    policy = _policy(0)
    base = dict(task=args.task, buffer=args.buffer, latency=args.latency, seed=0, obs="state",
                request_every=args.request_every or None, max_steps=args.max_steps)
    times = {"batched": 0.0, "sequential": 0.0}
    cpu = {"batched": 0.0, "sequential": 0.0}
    counts = {"batched": 0, "sequential": 0}
    steps = {"batched": 0, "sequential": 0}
    same = True
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = ("batched", "sequential") if r % 2 == 0 else ("sequential", "batched")
            for mode in order:
                n = args.batch if mode == "batched" else args.sequential_trials
                cfg = SimTrialConfig(trials=n, batch=args.batch if mode == "batched" else 1, **base)
                out = Path(tmp) / f"{mode}-{r}.jsonl"
                t0, c0 = time.perf_counter(), time.process_time()
                with contextlib.redirect_stdout(sys.stderr):  # stdout carries the one JSON line only
                    run_sim_trials(policy, out, cfg)
                times[mode] += time.perf_counter() - t0
                cpu[mode] += time.process_time() - c0
                counts[mode] += n
                steps[mode] += sum(int(rec.extra["steps"]) for rec in read_records(out))
            k = args.sequential_trials
            batched = [asdict(x) for x in read_records(Path(tmp) / f"batched-{r}.jsonl")][:k]
            single = [asdict(x) for x in read_records(Path(tmp) / f"sequential-{r}.jsonl")]
            same &= batched == single[: len(batched)]
    rate = {m: counts[m] / times[m] for m in times}
    cpu_rate = {m: counts[m] / cpu[m] for m in cpu}
    line = {
        "bench": "eval",
        "task": args.task, "buffer": args.buffer, "latency": args.latency,
        "request_every": args.request_every or None, "batch": args.batch, "rounds": args.rounds,
        "threads": args.threads, "cpus": os.cpu_count(),
        "trials": counts, "mean_steps": {m: steps[m] / max(1, counts[m]) for m in steps},
        "batched_trials_per_s": round(rate["batched"], 4),
        "sequential_trials_per_s": round(rate["sequential"], 4),
        "speedup": round(rate["batched"] / rate["sequential"], 2),
        "speedup_cpu_time": round(cpu_rate["batched"] / cpu_rate["sequential"], 2),
        "target_speedup": 10.0,
        "same_records": bool(same),
    }
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
