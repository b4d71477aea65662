"""Open-loop replay of recorded episodes: the paper's "replay-ability" test of data validity.

Each episode collected by `chi0 sim collect` stores its simulator task and exact initial
physics state (`sim_task`, `sim_initial_qpos/qvel/ctrl/qacc_warmstart`). Replay resets the
environment to that state and executes the recorded actions without feedback; an episode
"still succeeds" if the task's success condition is met at any step. Simulation is
deterministic, so an unmodified expert episode replays exactly; edited data (mirrored, sped
up, merged from elsewhere) shows whether it still describes a feasible execution.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from chi0.data import open_dataset
from chi0.keys import ACTION_KEY
from chi0.sim.tasks import TASKS, make_env


def initial_state_of(info: dict[str, Any], where: str = "") -> dict[str, np.ndarray]:
    keys = {"qpos": "sim_initial_qpos", "qvel": "sim_initial_qvel", "ctrl": "sim_initial_ctrl"}
    missing = [v for v in keys.values() if info.get(v) is None]
    if missing:
        raise KeyError(f"{where}: episode metadata lacks {missing} (the initial state recorded by chi0 sim collect)")
    state = {k: np.asarray(info[v], dtype=np.float64) for k, v in keys.items()}
    if info.get("sim_initial_qacc_warmstart") is not None:
        state["qacc_warmstart"] = np.asarray(info["sim_initial_qacc_warmstart"], dtype=np.float64)
    return state


def replay_actions(task: str, initial_state: dict[str, Any], actions: np.ndarray,
                   env_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Execute `actions` [T, 14] open-loop from `initial_state`; report success, score, steps."""
    actions = np.asarray(actions, dtype=np.float32)
    if actions.ndim != 2 or actions.shape[1] != 14:
        raise ValueError(f"replay: actions shape {actions.shape}, expected [T, 14]")
    env = make_env(task, max_steps=max(len(actions), 1), out_of_range="clip", **(env_kwargs or {}))
    env.reset(options={"initial_state": initial_state})
    info: dict[str, Any] = {"is_success": False, "score": 0, "milestones": []}
    steps = 0
    for a in actions:
        _, _, terminated, truncated, info = env.step(a)
        steps += 1
        if terminated or truncated:
            break
    env.close()
    return {"success": bool(info["is_success"]), "score": int(info["score"]), "steps": steps,
            "milestones": list(info["milestones"])}


def replay_dataset(root: str | os.PathLike[str], task: str | None = None,
                   episodes: list[int] | None = None) -> dict[str, Any]:
    """Replay episodes of the dataset at `root` open-loop from their recorded initial states.

    `task` overrides the recorded `sim_task` (e.g. to replay mirrored data in the mirrored
    task). Returns {"episodes": [{episode_index, task, success, recorded_success, score, steps}],
    "replayed", "succeeded", "success_rate", "failed_episodes"}.
    """
    ds = open_dataset(root)
    if task is not None and task not in TASKS:
        raise KeyError(f"unknown sim task {task!r}; expected one of {', '.join(TASKS)}")
    chosen = list(range(ds.num_episodes)) if episodes is None else [int(e) for e in episodes]
    rows = []
    for e in chosen:
        if not 0 <= e < ds.num_episodes:
            raise IndexError(f"{ds.root}: episode {e} out of range (dataset has {ds.num_episodes})")
        info = ds.episode_info(e)
        ep_task = task or info.get("sim_task")
        if not ep_task:
            raise KeyError(f"{ds.root}: episode {e} has no 'sim_task' metadata (not recorded by chi0 sim "
                           f"collect); name the task with --task (task= in Python)")
        state = initial_state_of(info, f"{ds.root} episode {e}")
        actions = ds.episode(e)[ACTION_KEY]
        res = replay_actions(ep_task, state, actions)
        rows.append({"episode_index": e, "task": ep_task, "recorded_success": info.get("success"), **res})
    n = len(rows)
    ok = sum(r["success"] for r in rows)
    return {"dataset": str(ds.root), "episodes": rows, "replayed": n, "succeeded": ok,
            "success_rate": ok / n if n else 0.0,
            "failed_episodes": [r["episode_index"] for r in rows if not r["success"]]}
