"""towel_fold: state-mode speed per CPU-second (beside transfer_cube, measured in alternation in this
process) and the scripted expert's quality: success and episode length from `default` (and the
mirrored task), recovery per failure family, success from `wide` and `ood`. Prints ONE JSON line.

    .venv/bin/python benchmarks/bench_towel.py                      # 20 default, 10 per family/init
    .venv/bin/python benchmarks/bench_towel.py --episodes 0 --recovery-episodes 0 --init-episodes 0  # speed
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from bench_sim import _cpu_rates, _expert_actions, _replayer  # the sibling benchmark's helpers


def _summary(res: list, control_hz: float = 50.0) -> dict[str, float]:
    steps = [r.steps for r in res]
    return {"n": len(res), "success": round(float(np.mean([r.success for r in res])), 4),
            "mean_seconds": round(float(np.mean(steps)) / control_hz, 2),
            "min_seconds": round(float(np.min(steps)) / control_hz, 2),
            "mean_score": round(float(np.mean([r.score for r in res])), 1),
            "mean_retries": round(float(np.mean([r.retries for r in res])), 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=20, help="default-init expert episodes (mirrored: half)")
    p.add_argument("--recovery-episodes", type=int, default=10, help="episodes per failure family")
    p.add_argument("--init-episodes", type=int, default=10, help="episodes from each of wide and ood")
    p.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    args = p.parse_args()
    os.environ.setdefault("CHI0_NO_PROGRESS", "1")
    from chi0.sim import FAILURE_STATES
    from chi0.sim.vector import expert_rollouts

    towel_actions = _expert_actions("towel_fold", 1300)
    cpu = _cpu_rates({"towel_fold": _replayer("towel_fold", towel_actions),
                      "transfer_cube": _replayer("transfer_cube", _expert_actions())})
    fig: dict[str, object] = {"bench": "towel", "state_steps_per_cpu_s": {k: round(v, 1) for k, v in cpu.items()},
                              "towel_vs_transfer_cube_per_cpu_s": round(cpu["towel_fold"] / cpu["transfer_cube"], 3),
                              "targets_met": {"towel_state_ge_100_per_core": cpu["towel_fold"] >= 100}}
    t0 = time.perf_counter()
    quality: dict[str, object] = {}
    if args.episodes > 0:
        quality["default"] = _summary(expert_rollouts("towel_fold", range(10_000, 10_000 + args.episodes),
                                                      num_workers=args.workers))
        quality["default_mirrored"] = _summary(expert_rollouts(
            "towel_fold_mirrored", range(10_000, 10_000 + max(1, args.episodes // 2)), num_workers=args.workers))
    if args.recovery_episodes > 0:
        quality["recovery"] = {name: _summary(expert_rollouts(
            "towel_fold", range(20_000, 20_000 + args.recovery_episodes), num_workers=args.workers,
            failure_state=name)) for name in FAILURE_STATES["towel_fold"]}
    if args.init_episodes > 0:
        quality["inits"] = {init: _summary(expert_rollouts(
            "towel_fold", range(30_000, 30_000 + args.init_episodes), num_workers=args.workers, init=init))
            for init in ("wide", "ood")}
    fig.update({"expert": quality, "episode_seconds": round(time.perf_counter() - t0, 1)})
    if "default" in quality:
        fig["targets_met"].update({"default_success_ge_0.9": quality["default"]["success"] >= 0.9,
                                   "default_min_seconds_ge_15": quality["default"]["min_seconds"] >= 15.0})
    if "recovery" in quality:
        fig["targets_met"]["recovery_ge_0.7_each"] = all(v["success"] >= 0.7 for v in quality["recovery"].values())
    print(json.dumps(fig))
    return 0


if __name__ == "__main__":
    sys.exit(main())
