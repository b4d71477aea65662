"""Evidence for Train-Deploy Alignment: every buffer strategy × injected delay, in simulated time.

For each (buffer, delay d ∈ {0, 4, 8, 12} ticks) the same episodes (same seeds) are run, so the
strategies are compared on paired trials. Reported per cell, mean ± standard error over episodes:
success rate, throughput (successful episodes per hour of simulated robot time), retries per
episode, score (0–100), mean absolute jerk and the jump at chunk boundaries (docs/deploy.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from chi0.deploy.buffers import make_buffer
from chi0.deploy.jobs import env_kwargs_for, robot_safety
from chi0.deploy.runtime import SimRunConfig, run_simulated
from chi0.utils import progress, summary_line, write_result
from chi0.utils.stats import mean_and_se

__all__ = ["DEFAULT_BUFFERS", "DEFAULT_DELAYS", "compare_buffers", "format_table"]

DEFAULT_BUFFERS: tuple[str, ...] = (
    "sync", "naive_async", "temporal_ensembling", "aggregate", "smoothing", "rtc", "smoothing+rtc",
)
DEFAULT_DELAYS: tuple[int, ...] = (0, 4, 8, 12)




def compare_buffers(
    policy: Any,
    *,
    task: str = "transfer_cube",
    buffers: Sequence[str] = DEFAULT_BUFFERS,
    delays: Sequence[int] = DEFAULT_DELAYS,
    episodes: int = 5,
    seed: int = 0,
    max_steps: int = 400,
    max_delta: float | None = 0.2,
    robot_factory: Callable[[int], Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    out: str | Path | None = None,
    policy_info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run every buffer × delay on `episodes` paired episodes; return (and write) the table.

    `policy` is a `Policy`, or a callable `(robot, seed) -> Policy` built per episode (re-seeded
    stochastic policies give every strategy identical noise; privileged policies such as
    `ExpertChunkPolicy` need the robot). `robot_factory(seed)` overrides the simulated robot
    (default: `SimRobot(task)` with the observations the policy needs).
    """
    from chi0.deploy.robot import SimRobot

    fixed = hasattr(policy, "predict_chunk")

    def get_robot(s: int) -> Any:
        if robot_factory is not None:
            return robot_factory(s)
        kw = dict(env_kwargs_for(policy) if fixed else {"obs": "state"}, **(env_kwargs or {}))
        return SimRobot(task, seed=s, **kw)

    cells: list[dict[str, Any]] = []
    grid = [(b, d) for b in buffers for d in delays]
    t0 = time.perf_counter()
    for name, delay in progress(grid, desc="buffers × delays", unit="cell"):
        per_ep: list[dict[str, Any]] = []
        for e in range(episodes):
            s = seed + e
            robot = get_robot(s)
            pol = None
            try:
                if hasattr(robot, "reset"):
                    robot.reset(seed=s)
                pol = policy if fixed else policy(robot, s)
                if fixed and callable(getattr(pol, "reseed", None)):
                    pol.reseed(s)  # every cell's episode e draws the same noise: paired across buffers
                safety = robot_safety(robot, pol.metadata.action_dim or None, max_delta)
                res = run_simulated(pol, robot, make_buffer(name), safety=safety,
                                    config=SimRunConfig(delay=int(delay), max_steps=max_steps))
            finally:
                if not fixed and pol is not None and hasattr(pol, "close"):
                    pol.close()
                if hasattr(robot, "close"):
                    robot.close()
            summ = res.summary()
            summ["sim_seconds"] = res.steps * res.control_period
            summ["seed"] = s
            per_ep.append(summ)
        sim_s = sum(ep["sim_seconds"] for ep in per_ep)
        successes = sum(bool(ep.get("is_success", False)) for ep in per_ep)
        cell: dict[str, Any] = {"buffer": name, "delay": int(delay), "episodes": episodes}
        for key, src in (("success_rate", "is_success"), ("score", "score"), ("retries", "retries"),
                         ("mean_abs_jerk", "mean_abs_jerk"), ("boundary_jump", "boundary_jump"),
                         ("step_change", "step_change"), ("held_ticks", "held_ticks"), ("steps", "steps")):
            vals = [float(ep[src]) for ep in per_ep if src in ep and ep[src] is not None]
            cell[key], cell[key + "_se"] = mean_and_se(vals)
        cell["throughput_per_hour"] = 3600.0 * successes / sim_s if sim_s > 0 else float("nan")
        cell["safety_rejected_chunks"] = int(sum(ep.get("chunks_rejected", 0) for ep in per_ep))
        # per-episode outcomes, keyed by seed: every buffer runs the same seeds, so they compare paired
        cell["trials"] = [{"seed": ep["seed"], "success": bool(ep.get("is_success", False)),
                           "score": None if ep.get("score") is None else float(ep["score"]),
                           "retries": int(ep.get("retries") or 0), "duration_s": float(ep["sim_seconds"])}
                          for ep in per_ep]
        cells.append(cell)
    result: dict[str, Any] = {
        "task": task,
        "policy": dict(policy.metadata.extra) if fixed else dict(policy_info or {"policy_type": "factory"}),
        "buffers": list(buffers),
        "delays": [int(d) for d in delays],
        "episodes": episodes,
        "seed": seed,
        "max_steps": max_steps,
        "cells": cells,
        "wall_seconds": time.perf_counter() - t0,
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        result["result_path"] = str(write_result(out / "deploy_compare.json", "deploy_compare", result))
    best = max(cells, key=lambda c: (np.nan_to_num(c["success_rate"], nan=-1), -np.nan_to_num(c["boundary_jump"])))
    print(summary_line("deploy_compare", cells=len(cells), episodes=episodes, best_buffer=best["buffer"],
                       best_delay=best["delay"], best_success=best["success_rate"]))
    return result


def format_table(result: dict[str, Any]) -> str:
    """A plain-text table of a `compare_buffers` result (for reports and the CLI)."""
    head = f"{'buffer':22s} {'d':>3s} {'SR':>6s} {'score':>7s} {'retry':>6s} {'thr/h':>7s} {'jerk':>10s} {'jump':>8s}"
    lines = [head, "-" * len(head)]
    for c in result["cells"]:
        lines.append(
            f"{c['buffer']:22s} {c['delay']:3d} {c['success_rate']:6.2f} {c['score']:7.1f} {c['retries']:6.2f} "
            f"{c['throughput_per_hour']:7.1f} {c['mean_abs_jerk']:10.3g} {c['boundary_jump']:8.4f}"
        )
    return "\n".join(lines)
