"""Shared machinery of the designed failure states (heuristic DAgger: start where policies fail).

Each family (chi0.sim.tasks) lists its failure states in its registry entry. Some are initial-state
changes (an object rotated or pushed out of the usual region); the others are reached by running
the family's expert to the moment the failure happens in deployment (the cube lifted, the grasp
closing) and then applying it (open the gripper and drop the object beside it, shift the object so
the grasp misses or lands off-centre). All draws use the environment's seeded generator, so
`reset(seed=s, options={"failure_state": name})` is reproducible.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from chi0.sim.model import GRIPPER_POS_OPEN
from chi0.sim.perturb import Perturbations
from chi0.sim.spec import yaw_quat

MAX_PREFIX = 400
"""Control steps the expert may take to reach a failure point (a family may allow more)."""


def place(env: Any, obj: str, xy: np.ndarray, yaw: float) -> None:
    """Put a rigid object at rest on the table at `xy`, turned by `yaw`."""
    ob = env.objects[obj]
    env.data.qpos[ob.qpos:ob.qpos + 3] = [xy[0], xy[1], env.spec_task.rest_z[obj]]
    env.data.qpos[ob.qpos + 3:ob.qpos + 7] = yaw_quat(yaw)
    env.data.qvel[ob.dof:ob.dof + 6] = 0.0


def open_gripper(env: Any, side: str) -> None:
    """Open one gripper at once (fingers and command)."""
    arm = env.arms[side]
    env.data.qpos[arm.finger_qpos[0]] = GRIPPER_POS_OPEN - 0.001
    env.data.qpos[arm.finger_qpos[1]] = -(GRIPPER_POS_OPEN - 0.001)
    env.data.qvel[arm.dof[-1] + 1: arm.dof[-1] + 3] = 0.0
    env.data.ctrl[arm.ctrl[6]] = GRIPPER_POS_OPEN
    env.data.ctrl[arm.ctrl[7]] = -GRIPPER_POS_OPEN


def run_expert_until(env: Any, done: Callable[[Any], bool], expert: Any | None = None,
                     max_prefix: int = MAX_PREFIX) -> Any:
    """Step the family's expert (no perturbations) until `done(expert)`; the steps are not part of the
    episode. `expert`: carry on with this one (its memory intact) instead of a fresh one."""
    saved = env.perturbations
    env.perturbations = Perturbations()
    try:
        env.facts = env.reader.read(env.data)
        expert = expert or env.family.expert(env)
        for _ in range(max_prefix):
            if done(expert):
                return expert
            env.step(expert.act())
        raise RuntimeError(f"{env.task}: the expert did not reach the failure point within {max_prefix} steps")
    finally:
        env.perturbations = saved


def ring(rng: np.random.Generator, lo: float, hi: float) -> np.ndarray:
    """A horizontal offset of length in [lo, hi) in a uniformly drawn direction."""
    ang = rng.uniform(0, 2 * np.pi)
    return rng.uniform(lo, hi) * np.array([np.cos(ang), np.sin(ang)])


def far_xy(rng: np.random.Generator, s: float, x_rng: tuple[float, float], y_mid: float = 0.5) -> np.ndarray:
    """A spot outside the default region: beyond its x range or y range."""
    if rng.random() < 0.5:
        x = rng.uniform(*x_rng)
        y = rng.uniform(0.4, 0.6)
    else:
        x = rng.uniform(min(x_rng[0], 0.0 + 0.02), x_rng[1] - 0.06)
        y = y_mid + rng.choice([-1, 1]) * rng.uniform(0.11, 0.15)
    return np.array([x * s, y])
