"""Evidence that the operator profiles differ in quality: success, duration and retries per profile.

Runs `--episodes` state-mode episodes per profile (seeds 0..N-1, the same initial states for
every profile, interleaved seed by seed) through `chi0.sim.collect.run_episode`, appending one JSON line per episode to
`--out` (resumable: finished (task, profile, seed) rows are skipped on a rerun). Prints a
markdown table and ONE JSON line of figures at the end: `ordered` (success better > okay > worse,
episode seconds and retries the other way) and `separated` (each step in success rate larger than
twice its standard error).

    nohup nice -n 10 .venv/bin/python benchmarks/operator_evidence.py --task transfer_cube --episodes 100 --workers 2 \\
        --out runs/operators_tc.jsonl > runs/operators_tc.log 2>&1 &
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing
import os
import sys
from pathlib import Path

import numpy as np


def _done(path: Path) -> set[tuple[str, str, int]]:
    if not path.exists():
        return set()
    out = set()
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by an interrupted run: redone
        out.add((row["task"], row["operator"], int(row["seed"])))
    return out


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def _episode(job: tuple[str, str, int, int]) -> dict:
    """One episode's row (a module-level function, so that worker processes can run it)."""
    from chi0.sim.collect import CollectConfig, run_episode

    task, name, episodes, i = job
    cfg = CollectConfig(task=task, episodes=episodes, operators={name: 1.0}, seed=0)
    info = run_episode(cfg, i)["info"]
    return {"task": task, "operator": name, "seed": info["seed"], "success": info["success"],
            "seconds": info["seconds"], "retries": info["retries"], "score": info["score"],
            "drops": info["operator_drops"], "pauses": info["operator_pauses"],
            "approach_errors": info["operator_approach_errors"], "speed": info["operator_speed"],
            "stage_regressions": info["stage_regressions"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="transfer_cube")
    p.add_argument("--episodes", type=int, default=100, help="episodes per profile")
    p.add_argument("--out", required=True, help="JSON-lines file (appended, resumable)")
    p.add_argument("--workers", type=int, default=1, help="episodes run in this many processes at once")
    args = p.parse_args(argv)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from chi0.sim.operators import OPERATORS
    from chi0.utils import progress

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    # seed-major order: a run cut short still has (nearly) as many episodes of every profile
    todo = [(name, i) for i in range(args.episodes) for name in OPERATORS
            if (args.task, name, i) not in done]
    jobs = [(args.task, name, args.episodes, i) for name, i in todo]
    with out.open("a") as fh, multiprocessing.get_context("spawn").Pool(max(1, args.workers)) as pool:
        # imap keeps the seed-major order in the file; each row is flushed as soon as it is in order
        for row in progress(pool.imap(_episode, jobs), total=len(jobs), desc=f"operators {args.task}",
                            unit="episode"):
            fh.write(json.dumps(row) + "\n")
            fh.flush()

    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r["task"] == args.task and r["seed"] < args.episodes]
    table = {}
    print(f"| {args.task} profile | episodes | success | seconds (mean ± SE) | seconds, successes | retries | drops |")
    print("|---|---|---|---|---|---|---|")
    for name in OPERATORS:
        sel = [r for r in rows if r["operator"] == name]
        if not sel:
            continue
        sr = np.array([r["success"] for r in sel], dtype=float)
        sec = np.array([r["seconds"] for r in sel])
        won = sec[sr > 0]
        ret = np.array([r["retries"] for r in sel], dtype=float)
        drops = np.array([r["drops"] for r in sel], dtype=float)
        table[name] = {"episodes": len(sel), "success_rate": float(sr.mean()), "success_se": _se(sr),
                       "seconds": float(sec.mean()), "seconds_se": _se(sec),
                       "success_seconds": float(won.mean()) if len(won) else None, "success_seconds_se": _se(won),
                       "retries": float(ret.mean()), "retries_se": _se(ret), "drops": float(drops.mean())}
        won_text = f"{won.mean():.1f} ± {_se(won):.1f}" if len(won) else "–"
        print(f"| {name} | {len(sel)} | {100 * sr.mean():.0f} ± {100 * _se(sr):.0f} % | {sec.mean():.1f} ± "
              f"{_se(sec):.1f} | {won_text} | {ret.mean():.2f} ± {_se(ret):.2f} | {drops.mean():.2f} |")
    pairs = [(table[a], table[b]) for a, b in itertools.pairwise(OPERATORS) if a in table and b in table]
    ordered = all(a["success_rate"] > b["success_rate"] and a["seconds"] < b["seconds"] and a["retries"] < b["retries"]
                  for a, b in pairs)
    # "clearly": each step down in success rate exceeds twice its standard error
    separated = all(a["success_rate"] - b["success_rate"] > 2 * np.hypot(a["success_se"], b["success_se"])
                    for a, b in pairs)
    print(json.dumps({"task": args.task, "obs": "state", "operators": table, "ordered": ordered,
                      "separated": separated}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
