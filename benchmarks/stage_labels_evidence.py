"""Post-hoc stage labels over many seeds: the evidence-sized check of tests/sim/test_stages.py, as a
resumable script with per-seed figures.

Same protocol as `test_stage_labels_clean_over_200_seeds`: seeds 0..N-1 in state mode, every
fourth one (i % 4 == 3) driven by a worse operator, whose drops exercise the explained-regression
path; each episode's labels must pass `chi0.sim.stages.check_labels`. One JSON line per episode is
appended to `--out` (finished seeds are skipped on a rerun); the end prints ONE JSON line: seeds,
label failures, explained regressions, expert successes, and the expert episodes that regressed.

    nohup nice -n 10 .venv/bin/python benchmarks/stage_labels_evidence.py --task handover_bin_mirrored \\
        --out runs/stages_hbm.jsonl > runs/stages_hbm.log 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="handover_bin_mirrored")
    p.add_argument("--seeds", type=int, default=200)
    p.add_argument("--out", required=True, help="JSON-lines file (appended, resumable)")
    args = p.parse_args(argv)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from chi0.sim.collect import CollectConfig, run_episode
    from chi0.sim.stages import StageSegment, check_labels
    from chi0.utils import progress

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if out.exists():
        for line in out.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # cut by an interrupted run: redone
            if row["task"] == args.task:
                done.add(int(row["seed"]))
    todo = [i for i in range(args.seeds) if i not in done]
    with out.open("a") as fh:
        for i in progress(todo, desc=f"stage labels {args.task}", unit="episode"):
            worse = i % 4 == 3
            ep = run_episode(CollectConfig(task=args.task, episodes=args.seeds, seed=0,
                                           operators="worse:1" if worse else None, extra_steps_after_success=0), i)
            info = ep["info"]
            segs = [StageSegment(**d) for d in info["stage_segments"]]
            try:
                check_labels(ep["stage_index"], segs, ep["stage_progress_gt"])
                error = ""
            except ValueError as exc:
                error = str(exc)
            fh.write(json.dumps({"task": args.task, "seed": i, "who": "worse" if worse else "expert",
                                 "success": info["success"], "regressions": info["stage_regressions"],
                                 "reasons": [s.reason for s in segs if s.reason], "error": error}) + "\n")
            fh.flush()

    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r["task"] == args.task and r["seed"] < args.seeds]
    expert = [r for r in rows if r["who"] == "expert"]
    summary = {"task": args.task, "seeds": len(rows), "label_failures": [r["seed"] for r in rows if r["error"]],
               "explained_regressions": sum(r["regressions"] for r in rows),
               "operator_regressions": sum(r["regressions"] for r in rows if r["who"] != "expert"),
               "expert_episodes": len(expert), "expert_successes": sum(r["success"] for r in expert),
               "expert_with_regression": [(r["seed"], r["reasons"]) for r in expert if r["success"] and r["regressions"]]}
    print(json.dumps(summary))
    return 0 if not summary["label_failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
