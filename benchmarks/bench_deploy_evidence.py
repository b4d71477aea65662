"""Evidence table: every buffer × delay {0,4,8,12} in simulated time on the benchmark; prints ONE JSON line.

Policy: `--policy CKPT` (a trained chi0 checkpoint) or, by default, the expert-oracle chunk policy
(`chi0.eval.evidence.ExpertChunkPolicy`, the scripted expert rolled out H steps ahead in a cloned
simulation, with per-chunk noise `--chunk-noise` modelling a learned policy's chunk-to-chunk
inconsistency). Writes `deploy_compare.json` under `--out`.

Usage: .venv/bin/python benchmarks/bench_deploy_evidence.py --episodes 3 --out runs/deploy_evidence
"""

from __future__ import annotations

import argparse
import json

from chi0.eval.evidence import DEFAULT_BUFFERS, compare_buffers, format_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None, help="chi0 checkpoint (default: expert oracle)")
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--chunk-noise", type=float, default=0.02)
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--buffers", default=",".join(DEFAULT_BUFFERS))
    ap.add_argument("--delays", default="0,4,8,12")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.policy:
        from chi0.deploy.jobs import load_any_policy

        policy = load_any_policy(args.policy)
        info = None
    else:
        from chi0.eval.evidence import ExpertChunkPolicy

        def policy(robot, seed):
            return ExpertChunkPolicy(robot, chunk_length=50, chunk_noise=args.chunk_noise, seed=seed)

        info = {"policy_type": "expert_oracle", "chunk_noise": args.chunk_noise, "chunk_length": 50}
    result = compare_buffers(policy, task=args.task, buffers=args.buffers.split(","),
                             delays=[int(d) for d in args.delays.split(",")], episodes=args.episodes,
                             max_steps=args.max_steps, out=args.out, policy_info=info)
    print(format_table(result))
    print(json.dumps({"bench": "deploy_evidence", **{k: v for k, v in result.items() if k != "cells"},
                      "cells": result["cells"]}))


if __name__ == "__main__":
    main()
