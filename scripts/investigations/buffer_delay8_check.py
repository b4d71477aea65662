"""Is `smoothing+rtc` worse than `smoothing` at delay 8, and if so why? (issue 19, 3b)

Runs the buffer comparison (`chi0.eval.evidence.compare_buffers`, paired episodes: the same
seeds, the policy re-seeded per episode) at one delay for a few buffers, and the same policy with
RTC guidance at lower strength, then reports paired success differences against `smoothing`. Public chi0 APIs only (docs/eval.md "Findings").

    .venv/bin/python scripts/investigations/buffer_delay8_check.py --policy runs/tda_ablation/policy_X --episodes 40
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from chi0.deploy.jobs import load_any_policy
from chi0.eval.compare import compare_records
from chi0.eval.evidence import compare_buffers
from chi0.eval.records import TrialRecord
from chi0.utils import atomic_write_text, write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--delay", type=int, default=8)
    ap.add_argument("--buffers", default="naive_async,rtc,smoothing,smoothing+rtc")
    ap.add_argument("--guidance", default="5,1", help="RTC max guidance values to run the RTC buffers with")
    ap.add_argument("--out", default="runs/buffer_check")
    args = ap.parse_args()

    torch.set_num_threads(1)  # small models: one thread, like the recipe's workers

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cells: dict[str, dict] = {}
    buffers = args.buffers.split(",")
    for beta in [float(g) for g in args.guidance.split(",")]:
        pol = load_any_policy(args.policy, seed=0, max_guidance=beta)
        chosen = buffers if beta == float(args.guidance.split(",")[0]) else [b for b in buffers if "rtc" in b]
        table = compare_buffers(pol, buffers=chosen, delays=[args.delay], episodes=args.episodes, seed=30_000,
                                max_steps=400, env_kwargs={"perturbations": {"slip_prob": 0.01}})
        for c in table["cells"]:
            name = c["buffer"] if "rtc" not in c["buffer"] else f"{c['buffer']} (β={beta:g})"
            cells[name] = c

    def recs(name: str) -> list:
        return [TrialRecord(task="t", variant=name, success=t["success"], duration_s=t["duration_s"],
                            retries=t["retries"], seed=t["seed"], score=t["score"]) for t in cells[name]["trials"]]

    lines = ["| buffer | SR | jerk | boundary jump | ΔSR vs smoothing [95 % CI] |", "|---|---|---|---|---|"]
    result = {}
    for name, c in cells.items():
        row = {"success_rate": c["success_rate"], "mean_abs_jerk": c["mean_abs_jerk"],
               "boundary_jump": c["boundary_jump"]}
        ci = "—"
        if name != "smoothing" and "smoothing" in cells:
            comp = compare_records(f"{name} vs smoothing", "success_rate", [recs(name)], [recs("smoothing")])
            row["vs_smoothing"] = comp.to_dict()
            ci = f"{comp.diff:+.1f} [{comp.low:+.1f}, {comp.high:+.1f}] ({comp.status}; detectable ≥ {comp.mdd:.0f})"
        result[name] = row
        lines.append(f"| {name} | {100 * c['success_rate']:.1f} | {c['mean_abs_jerk']:.4g} | {c['boundary_jump']:.4g} | {ci} |")
    write_json(out / "buffer_check.json", {"policy": args.policy, "delay": args.delay, "episodes": args.episodes,
                                           "cells": result})
    atomic_write_text(out / "buffer_check.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
