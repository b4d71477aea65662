"""Experimental towel scene (chi0.sim.experimental.towel): control steps per CPU-second of the
towel scene driven by its scripted fold expert, beside the rigid transfer_cube state-mode env
measured in alternation in this process, and the expert's fold rate. Prints ONE JSON line.

    .venv/bin/python benchmarks/bench_towel_experimental.py --episodes 10
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--steps", type=int, default=750, help="control steps per fold episode (50 Hz)")
    ap.add_argument("--init", default="default")
    args = ap.parse_args()
    from chi0.sim import make_env
    from chi0.sim.experimental.towel import TowelFoldExpert, TowelScene, folded

    # speed: towel (actions from its expert, expert time excluded) vs the rigid env on held actions
    scene = TowelScene()
    scene.reset(args.init, np.random.default_rng(0))
    expert = TowelFoldExpert(scene)
    actions = [expert.act() for _ in range(1)]
    rigid = make_env("transfer_cube")
    rigid.reset(seed=0)
    hold = rigid.current_action()
    rates: dict[str, list[float]] = {"towel": [], "transfer_cube": []}
    for _ in range(6):
        for name, fn in (("towel", lambda: scene.step(actions[0])), ("transfer_cube", lambda: rigid.step(hold))):
            n, t0 = 0, time.process_time()
            while time.process_time() - t0 < 0.5:
                fn()
                n += 1
            rates[name].append(n / (time.process_time() - t0))
    speed = {k: float(np.median(v)) for k, v in rates.items()}

    ok, pair, area, cpu = [], [], [], 0.0
    for seed in range(args.episodes):
        scene = TowelScene()
        scene.reset(args.init, np.random.default_rng(seed))
        expert = TowelFoldExpert(scene)
        t0 = time.process_time()
        for _ in range(args.steps):
            scene.step(expert.act())
        cpu += time.process_time() - t0
        g = scene.geometry()
        ok.append(folded(g))
        pair.append(max(g.pair_dist))
        area.append(g.area_ratio)
    out = {"bench": "towel_experimental", "init": args.init, "episodes": args.episodes,
           "towel_steps_per_cpu_s": round(speed["towel"], 1),
           "transfer_cube_steps_per_cpu_s": round(speed["transfer_cube"], 1),
           "towel_vs_rigid": round(speed["towel"] / speed["transfer_cube"], 3),
           "with_expert_steps_per_cpu_s": round(args.episodes * args.steps / max(cpu, 1e-9), 1),
           "fold_rate": float(np.mean(ok)) if ok else None,
           "pair_dist_median_m": float(np.median(pair)) if pair else None,
           "area_ratio_median": float(np.median(area)) if area else None}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
