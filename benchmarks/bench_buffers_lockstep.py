"""Benchmark of the recipe's buffers table: cells in lockstep (`chi0.recipe.parts.LockstepCells`) vs one episode at a time.
Prints ONE JSON line.

Both runners fill the same buffers × delays table (`chi0.eval.evidence.compare_buffers`) with the
same policy (the recipe's default `PolicyConfig`, untrained weights seeded 0: speed depends on the
architecture, not on the weights), seeds and perturbations (the recipe's slips), in this process.
Rounds alternate which runner goes first, so a machine shared with other work slows both alike.
`speedup` is the ratio of wall-clock episodes/s, lockstep over one at a time; `speedup_cpu_time` the
same in this process's CPU time. `same_cells` says whether every cell's figures agree.

    .venv/bin/python benchmarks/bench_buffers_lockstep.py                       # 2 rounds, 16 episodes per cell
    .venv/bin/python benchmarks/bench_buffers_lockstep.py --episodes 4 --rounds 1 --max-steps 100   # a quick look
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time

KEYS = ("trials", "success_rate", "score", "retries", "mean_abs_jerk", "boundary_jump", "steps")


def _policy(seed: int):
    import torch

    from chi0.policy import FlowMatchingPolicy, PolicyConfig, unit_stats
    from chi0.policy.adapter import FlowPolicyAdapter

    torch.manual_seed(seed)
    return FlowPolicyAdapter(FlowMatchingPolicy(PolicyConfig(), stats=unit_stats(14)), seed=seed)


def _same(a: dict, b: dict) -> bool:
    """Equal figures, NaN equal to NaN (a cell with no retries has no jerk figure of its own)."""
    return all(a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]) for k in KEYS if k in a)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--buffers", default="sync,smoothing,smoothing+rtc")
    ap.add_argument("--delays", default="8")
    ap.add_argument("--episodes", type=int, default=16, help="episodes per cell")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--slip-prob", type=float, default=0.01)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.rounds < 1:
        ap.error("--episodes and --rounds must be at least 1")

    os.environ.setdefault("CHI0_NO_PROGRESS", "1")
    import torch

    from chi0.eval.evidence import compare_buffers
    from chi0.recipe.parts import LockstepCells

    torch.set_num_threads(args.threads)
    policy = _policy(0)
    kwargs = dict(task=args.task, buffers=args.buffers.split(","), delays=[int(d) for d in args.delays.split(",")],
                  episodes=args.episodes, seed=30_000, max_steps=args.max_steps,
                  env_kwargs={"perturbations": {"slip_prob": args.slip_prob, "action_noise": 0.0}})
    wall = {"one_at_a_time": 0.0, "lockstep": 0.0}
    cpu = dict.fromkeys(wall, 0.0)
    tables: dict[str, list] = {}
    load_before = os.getloadavg()[0]
    for r in range(args.rounds):
        for mode in (list(wall) if r % 2 == 0 else list(wall)[::-1]):
            cells = LockstepCells() if mode == "lockstep" else None
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                with contextlib.redirect_stdout(sys.stderr):  # stdout carries the one JSON line only
                    tables[mode] = compare_buffers(policy, run_cell=cells, **kwargs)["cells"]
            finally:
                if cells is not None:
                    cells.close()
            wall[mode] += time.perf_counter() - t0
            cpu[mode] += time.process_time() - c0
    episodes = args.rounds * args.episodes * len(tables["lockstep"])
    line = {
        "bench": "buffers_lockstep", "task": args.task, "buffers": kwargs["buffers"], "delays": kwargs["delays"],
        "episodes_per_cell": args.episodes, "rounds": args.rounds, "max_steps": args.max_steps,
        "threads": args.threads, "cpus": os.cpu_count(),
        "load": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "episodes_per_s": {m: round(episodes / wall[m], 3) for m in wall},
        "seconds": {m: round(wall[m], 2) for m in wall},
        "speedup": round(wall["one_at_a_time"] / wall["lockstep"], 2),
        "speedup_cpu_time": round(cpu["one_at_a_time"] / cpu["lockstep"], 2),
        "same_cells": all(_same(a, b) for a, b in zip(tables["one_at_a_time"], tables["lockstep"], strict=True)),
    }
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
