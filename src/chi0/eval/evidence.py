"""Evidence for Train-Deploy Alignment: every buffer strategy × injected delay, in simulated time.

For each (buffer, delay d ∈ {0, 4, 8, 12} ticks) the same episodes (same seeds) are run, so the
strategies are compared on paired trials. Reported per cell, mean ± standard error over episodes:
success rate, throughput (successful episodes per hour of simulated robot time), retries per
episode, score (0–100), mean absolute jerk and the jump at chunk boundaries (docs/deploy.md).

The evidence can be gathered before any policy is trained with `ExpertChunkPolicy`, an oracle
chunk policy: the scripted expert rolled out H steps ahead. It answers each request with the
actions the closed-loop expert would take over the next H ticks, computed in a private copy of the
simulation cloned from the robot's true state at request time (privileged: it reads the env, not
the observation). Optional per-chunk noise — an offset plus a drift across the chunk, fresh for
every chunk — models the chunk-to-chunk inconsistency of a learned policy, which is what makes
chunk boundaries jump. Given an RTC prefix it returns the idealised inpainting result (the chunk
blended into the prefix with RTC's soft mask), since the scripted expert has no flow to guide. It
is not a learned policy and results say so.

The expert has memory (speed-limited reference poses, gripper ramps, "closing for n steps"
counters). A fresh expert per request would forget it and stall when requests come often, so the
oracle keeps the memory after each planned step and resumes the next plan from the memory after
the number of ticks that actually elapsed since the previous request.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from chi0.deploy.episode import EpisodeConfig, RunResult, env_kwargs_for, run_episode
from chi0.policy.protocol import Indicator, Observation, PolicyMetadata
from chi0.policy.rtc import prefix_weights
from chi0.utils import progress, summary_line, write_result
from chi0.utils.stats import mean_and_se

__all__ = ["DEFAULT_BUFFERS", "DEFAULT_DELAYS", "ExpertChunkPolicy", "compare_buffers", "format_table"]

DEFAULT_BUFFERS: tuple[str, ...] = (
    "sync", "naive_async", "temporal_ensembling", "aggregate", "smoothing", "rtc", "smoothing+rtc",
)
DEFAULT_DELAYS: tuple[int, ...] = (0, 4, 8, 12)

CellRunner = Callable[[Any, EpisodeConfig, list[int], Callable[[int], Any]], Sequence[RunResult]]
"""`(policy, config, seeds, make_robot) -> one RunResult per seed, in seed order`: how one buffer ×
delay cell's episodes run (`make_robot(seed)` builds a robot as `compare_buffers` would)."""


def compare_buffers(
    policy: Any,
    *,
    task: str = "transfer_cube",
    buffers: Sequence[str] = DEFAULT_BUFFERS,
    delays: Sequence[int] = DEFAULT_DELAYS,
    episodes: int = 5,
    seed: int = 0,
    max_steps: int | None = None,
    max_delta: float | None = 0.2,
    robot_factory: Callable[[int], Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    out: str | Path | None = None,
    policy_info: dict[str, Any] | None = None,
    run_cell: CellRunner | None = None,
    keep_episodes: bool = False,
) -> dict[str, Any]:
    """Run every buffer × delay on `episodes` paired episodes; return (and write) the table.

    `policy` is a `Policy`, or a callable `(robot, seed) -> Policy` built per episode (re-seeded
    stochastic policies give every strategy identical noise; privileged policies such as
    `ExpertChunkPolicy` need the robot). `robot_factory(seed)` overrides the simulated robot
    (default: `SimRobot(task)` with the observations the policy needs). `run_cell` runs one
    cell's episodes for a fixed `policy` some other way (the recipe passes the lockstep runner of
    `chi0.deploy.episode.run_lockstep`, which must give the same results as one at a time); default: one at a time.
    `keep_episodes`: each cell also carries its `episode_summaries`, so that tables of disjoint seed ranges can
    be joined into one (`summarise_cell` over their concatenation).
    """
    fixed = hasattr(policy, "predict_chunk")
    if max_steps is None:  # the sim task's own trial limit (docs/sim.md "Trial limits"), as `chi0 eval sim` uses
        from chi0.sim.tasks import get_task  # optional [sim] extra (as below)

        max_steps = 400 if robot_factory is not None else int(get_task(task).max_steps)

    def get_robot(s: int) -> Any:
        if robot_factory is not None:
            return robot_factory(s)
        from chi0.sim.robot import SimRobot  # optional [sim] extra (as the oracle's below)

        kw = dict(env_kwargs_for(policy) if fixed else {"obs": "state"}, **(env_kwargs or {}))
        return SimRobot(task, seed=s, **kw)

    cells: list[dict[str, Any]] = []
    grid = [(b, d) for b in buffers for d in delays]
    t0 = time.perf_counter()
    seeds = [seed + e for e in range(episodes)]

    def one(s: int, config: EpisodeConfig) -> RunResult:
        robot = get_robot(s)
        pol = None
        try:
            if hasattr(robot, "reset"):
                robot.reset(seed=s)
            pol = policy if fixed else policy(robot, s)
            if fixed and callable(getattr(pol, "reseed", None)):
                pol.reseed(s)  # every cell's episode e draws the same noise: paired across buffers
            return run_episode(pol, robot, config)
        finally:
            if not fixed and pol is not None and hasattr(pol, "close"):
                pol.close()
            if hasattr(robot, "close"):
                robot.close()

    for name, delay in progress(grid, desc="buffers × delays", unit="cell"):
        config = EpisodeConfig(buffer=name, delay=int(delay), max_steps=max_steps, max_delta=max_delta)
        if run_cell is not None and fixed:
            results = list(run_cell(policy, config, seeds, get_robot))
        else:
            results = [one(s, config) for s in seeds]
        per_ep = episode_summaries(seeds, results)
        cell = summarise_cell(name, int(delay), per_ep)
        if keep_episodes:
            cell["episode_summaries"] = per_ep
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


def episode_summaries(seeds: Sequence[int], results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """One summary per episode of a cell, with its seed and simulated seconds."""
    per_ep: list[dict[str, Any]] = []
    for s, res in zip(seeds, results, strict=True):
        summ = res.summary()
        summ["sim_seconds"] = res.steps * res.control_period
        summ["seed"] = s
        per_ep.append(summ)
    return per_ep


def summarise_cell(buffer: str, delay: int, per_ep: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A buffers-table cell from its episodes' summaries (in seed order): means ± SE, throughput and the
    per-episode outcomes the paired comparisons read."""
    sim_s = sum(ep["sim_seconds"] for ep in per_ep)
    successes = sum(bool(ep.get("is_success", False)) for ep in per_ep)
    cell: dict[str, Any] = {"buffer": buffer, "delay": int(delay), "episodes": len(per_ep)}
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
    return cell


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


# ---------------------------------------------------------------------------------------------
# The oracle chunk policy (see the module docstring)

_ENV_FIELDS = {"env", "spec", "ctl", "arm", "ik", "side"}


def _memory(expert: Any) -> dict[str, Any]:
    own = {k: copy.deepcopy(v) for k, v in vars(expert).items() if k not in _ENV_FIELDS}
    arms = {side: {k: copy.deepcopy(v) for k, v in vars(c).items() if k not in _ENV_FIELDS}
            for side, c in expert.ctl.items()}
    return {"own": own, "arms": arms}


def _restore(expert: Any, mem: dict[str, Any]) -> None:
    for k, v in mem["own"].items():
        setattr(expert, k, copy.deepcopy(v))
    for side, fields in mem["arms"].items():
        for k, v in fields.items():
            setattr(expert.ctl[side], k, copy.deepcopy(v))



class ExpertChunkPolicy:
    """`Policy` whose chunk is the expert's next `chunk_length` actions from the robot's current state."""

    def __init__(self, robot: Any, *, chunk_length: int = 50, chunk_noise: float = 0.0, seed: int = 0,
                 rtc_schedule: str | None = "exp") -> None:
        from chi0.sim import make_env  # optional [sim] extra: only the oracle needs the benchmark

        env = getattr(robot, "env", None)
        if env is None or not hasattr(env, "get_state"):
            raise TypeError("ExpertChunkPolicy: needs a SimRobot over chi0.sim.make_env (it reads env.get_state())")
        self.env = env
        self.plan_env = make_env(env.task, seed=seed, max_steps=10**6)
        self.plan_env.reset(seed=seed)
        self.chunk_length = int(chunk_length)
        self.chunk_noise = float(chunk_noise)
        self.rtc_schedule = rtc_schedule
        self._rng = np.random.default_rng(seed)
        self.calls = 0
        self._memories: list[dict[str, Any]] = []
        self._last_tick: int | None = None
        lo, hi = env.action_space.low, env.action_space.high
        self._lo, self._hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        self._metadata = PolicyMetadata(
            action_dim=int(lo.shape[0]), chunk_length=self.chunk_length, control_rate_hz=50.0,
            state_dim=int(lo.shape[0]),
            extra={"policy_type": "expert_oracle", "chunk_noise": self.chunk_noise, "task": env.task},
        )

    @property
    def metadata(self) -> PolicyMetadata:
        return self._metadata

    def predict_chunk(self, observation: Observation, *, prefix: np.ndarray | None = None, delay: int = 0,
                      indicator: Indicator = None) -> np.ndarray:
        from chi0.sim import make_expert  # optional [sim] extra (as above)

        self.calls += 1
        plan = self.plan_env
        plan.set_state(self.env.get_state())
        plan.facts = plan.reader.read(plan.data)  # what the expert reads; set_state leaves it stale
        expert = make_expert(plan)
        tick = int(getattr(self.env, "step_count", 0))
        if self._last_tick is not None and self._memories:
            elapsed = tick - self._last_tick
            if elapsed >= 1:  # beyond the plan (e.g. sync waited): the robot ran it all, then held
                _restore(expert, self._memories[min(elapsed, len(self._memories)) - 1])
        self._last_tick = tick
        self._memories = []
        out = np.empty((self.chunk_length, self._metadata.action_dim), np.float32)
        for i in range(self.chunk_length):
            a = np.clip(expert.act(), self._lo, self._hi)
            out[i] = a
            self._memories.append(_memory(expert))
            plan.step(a)
        if self.chunk_noise:
            A = out.shape[1]
            offset = self._rng.standard_normal(A) * self.chunk_noise
            drift = self._rng.standard_normal(A) * self.chunk_noise
            ramp = np.linspace(0.0, 1.0, self.chunk_length, dtype=np.float32)[:, None]
            out = np.clip(out + (offset + ramp * drift).astype(np.float32), self._lo, self._hi)
        if prefix is not None and len(prefix) and self.rtc_schedule is not None:
            out = self._inpaint(out, np.asarray(prefix, np.float32), int(delay))
        return out

    def _inpaint(self, chunk: np.ndarray, prefix: np.ndarray, delay: int) -> np.ndarray:
        """Idealised RTC: blend the chunk into the frozen prefix with RTC's soft mask W (1 for the first
        `delay` actions, decaying after) — the fixed point guided inpainting aims at."""
        P = min(len(prefix), len(chunk))
        w = prefix_weights(len(chunk), P, delay, self.rtc_schedule).numpy()[:P, None]
        chunk = chunk.copy()
        chunk[:P] = w * prefix[:P] + (1.0 - w) * chunk[:P]
        return chunk

    def close(self) -> None:
        self.plan_env.close()
