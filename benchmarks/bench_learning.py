"""Learning curve of the default policy: success against training minutes on mixed-operator demonstrations.

Where must the training budget be for a task to leave the floor? For each point it trains the default
`chi0 train` policy with a time budget (`--max-time`: the cosine schedule ends by then) on the same
demonstrations, then runs `--trials` simulated trials (`sync` buffer, delay 0, no slips, the task's own
trial limit) and records success rate (95 % Wilson interval), task score, duration and how trials ended.

    .venv/bin/python benchmarks/bench_learning.py --task transfer_cube --minutes 1,2,5 --out runs/learning
    .venv/bin/python benchmarks/bench_learning.py --task handover_bin --minutes 5,10,20 --out runs/learning

Resumable: demonstrations, each point's checkpoint and its trial records are kept under `--out/<task>/`
and reused when the run is started again (a point is recomputed only when missing). Prints one JSON line
per point as it finishes and a final JSON line with the whole curve; writes `curve.json` and
`curve.png` beside them. Run it on an otherwise idle machine: the budget is wall time (`--threads`, default 1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

OPERATORS = "better:0.3,okay:0.4,worse:0.3"


def _demos(root: Path, task: str, episodes: int, seed: int, workers: int) -> Path:
    from chi0.sim.collect import CollectConfig, collect

    out = root / "demos"
    if not (out / "meta" / "info.json").is_file():
        collect(out, CollectConfig(task=task, episodes=episodes, obs="state", seed=seed, workers=workers,
                                   operators=OPERATORS, only_success=True))
    return out


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (sensible at 0 and n, unlike mean ± 1.96 SE)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def _point(root: Path, demos: Path, task: str, minutes: float, trials: int, seed: int) -> dict[str, Any]:
    import torch

    from chi0.eval.records import read_records
    from chi0.eval.sim import SimTrialConfig, end_reason_counts, run_sim_trials
    from chi0.eval.summary import summarise_records
    from chi0.train import TrainConfig, train_policy
    from chi0.utils import read_json

    folder = root / f"train_{minutes:g}min"
    if not (folder / "train_result.json").is_file():
        # a time budget governs: epochs high enough never to end the run first
        train_policy(demos, folder, TrainConfig(max_time_s=minutes * 60.0, epochs=10_000, seed=seed, plot=True))
    trained = read_json(folder / "train_result.json")
    records = root / f"trials_{minutes:g}min.jsonl"
    if not records.is_file() or len(read_records(records)) < trials:
        records.unlink(missing_ok=True)
        run_sim_trials(folder, records, SimTrialConfig(task=task, buffer="sync", latency=0, trials=trials,
                                                       seed=100_000, perturbations=None))
    recs = read_records(records)
    summ = summarise_records(records)
    wins = sum(1 for r in recs if r.success)
    lo, hi = wilson(wins, len(recs))
    durations = [r.duration_s for r in recs]
    return {"task": task, "minutes": minutes, "threads": torch.get_num_threads(), "train_time_s": round(float(trained["train_time_s"]), 1),
            "steps": int(trained["steps"]), "epochs": round(float(trained.get("epochs") or 0.0), 2),
            "val_loss": trained.get("val_loss"), "trials": len(recs), "successes": wins,
            "success_rate": round(wins / max(1, len(recs)), 3), "sr_ci95": [round(lo, 3), round(hi, 3)],
            "score": summ["average_score"], "mean_duration_s": round(sum(durations) / max(1, len(durations)), 2),
            "end_reasons": end_reason_counts(recs)}


def _plot(points: list[dict[str, Any]], path: Path) -> None:
    from chi0.utils.figures import pyplot, save_png

    plt = pyplot()
    xs = [p["minutes"] for p in points]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    sr = [100 * p["success_rate"] for p in points]
    err = [[100 * (p["success_rate"] - p["sr_ci95"][0]) for p in points],
           [100 * (p["sr_ci95"][1] - p["success_rate"]) for p in points]]
    ax.errorbar(xs, sr, yerr=err, marker="o", capsize=3, label="success rate (95 % Wilson)")
    ax.plot(xs, [p["score"]["mean"] if p["score"] else float("nan") for p in points], "s--", label="task score")
    ax.set_xlabel(f"training minutes (wall, {points[0].get('threads', 1)} torch thread(s))")
    ax.set_ylabel("% / score of 100")
    ax.set_ylim(0, 100)
    ax.set_title(f"{points[0]['task']}: learning curve of the default policy")
    ax.grid(alpha=0.3)
    ax.legend()
    save_png(fig, path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--minutes", default="1,2,5", help="training budgets, comma-separated minutes")
    ap.add_argument("--episodes", type=int, default=60, help="demonstration attempts (successful ones are kept)")
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2, help="processes collecting demonstrations")
    ap.add_argument("--out", type=Path, default=Path("runs/learning"))
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the training (default 1: what each "
                                                            "recipe worker gets, and robust to a busy second core)")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(args.threads)
    from chi0.utils import write_json

    root = args.out / args.task
    root.mkdir(parents=True, exist_ok=True)
    demos = _demos(root, args.task, args.episodes, args.seed, args.workers)
    points = []
    for m in (float(x) for x in args.minutes.split(",") if x):
        points.append(_point(root, demos, args.task, m, args.trials, args.seed))
        print(json.dumps(points[-1]), flush=True)
    write_json(root / "curve.json", {"task": args.task, "operators": OPERATORS, "episodes": args.episodes,
                                     "points": points})
    _plot(points, root / "curve.png")
    print(json.dumps({"bench": "learning", "task": args.task, "points": [
        {k: p[k] for k in ("minutes", "steps", "success_rate", "sr_ci95", "score")} for p in points]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
