"""towel_fold's designed failure states (heuristic DAgger: start where fold policies fail).

Each is reached by running the scripted expert to the moment the failure happens in deployment
and then applying it, or (towel_twisted) by changing the initial state. All draws use the env's
seeded generator, so `reset(seed=s, options={"failure_state": name})` is reproducible.

- corner_slipped: during the fold carry, one gripper lets its corner go in mid-air.
- one_corner_held: early in the lift, one corner comes loose; the other arm still holds its own.
- towel_twisted: the flat towel lies turned by 25-40° (either way) and shifted.
- fold_misaligned: the fold was laid one vertex row short or long and released: the near corners
  lie 6 cm off their far partners.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from chi0.sim.failures import run_expert_until
from chi0.sim.model import ARM_SIDES, GRIPPER_POS_OPEN
from chi0.sim.tasks.towel.env import TOWEL_INITS, TowelFoldEnv
from chi0.sim.tasks.towel.expert import TowelFoldExpert

MAX_PREFIX = 1600
TWIST = (np.deg2rad(25), np.deg2rad(40))
MISFOLD_YAW = np.deg2rad(10.0)


def _run_expert_until(env: TowelFoldEnv, done: Callable[[TowelFoldExpert], bool],
                      expert: TowelFoldExpert | None = None) -> TowelFoldExpert:
    """The rigid tasks' prefix runner with the towel's longer limit (a fold takes ~1000 steps)."""
    return run_expert_until(env, done, expert, max_prefix=MAX_PREFIX)


def _let_go(env: TowelFoldEnv, side: str) -> None:
    """Open one gripper at once and drop whatever it had pinned."""
    arm = env.arms[side]
    d = env.data
    d.eq_active[env.towel.pin_eq[side]] = 0
    d.qpos[arm.finger_qpos[0]] = GRIPPER_POS_OPEN - 0.001
    d.qpos[arm.finger_qpos[1]] = -(GRIPPER_POS_OPEN - 0.001)
    d.ctrl[arm.ctrl[6]] = GRIPPER_POS_OPEN
    d.ctrl[arm.ctrl[7]] = -GRIPPER_POS_OPEN


def _both_held(env: TowelFoldEnv) -> bool:
    f = env.facts
    return f is not None and f.held_edge is not None


def _corner_slipped(env: TowelFoldEnv, rng: np.random.Generator) -> None:
    frac = rng.uniform(0.2, 0.6)  # how far into the carry it slips
    size = env.towel_config.size
    _run_expert_until(env, lambda ex: _both_held(env) and ex.target and env.facts.partner_dist() < (1 - frac) * size)
    _let_go(env, ARM_SIDES[int(rng.integers(2))])


def _one_corner_held(env: TowelFoldEnv, rng: np.random.Generator) -> None:
    height = rng.uniform(0.02, 0.05)
    _run_expert_until(env, lambda ex: _both_held(env) and min(env.facts.corners[c][2] for c in env.facts.held_edge)
                      > height)
    _let_go(env, ARM_SIDES[int(rng.integers(2))])


def _towel_twisted(env: TowelFoldEnv, rng: np.random.Generator) -> None:
    (x_lo, x_hi), y_half, _ = TOWEL_INITS["default"]
    off = np.array([env.spec_task.x_sign * rng.uniform(x_lo, x_hi), rng.uniform(-y_half, y_half)])
    yaw = rng.choice([-1.0, 1.0]) * rng.uniform(*TWIST)
    env.towel.place(env.data, off, float(yaw))


def _fold_misaligned(env: TowelFoldEnv, rng: np.random.Generator) -> None:
    """A fold laid one vertex row short of the far edge or one row beyond it, and released: both
    near corners rest 2 spacings (6 cm) off their far partners, the towel turned by up to 10°.

    Only a crease along a vertex row is an isometry of the triangulated membrane (no bending
    stiffness), so only such a fold holds still. A sheared fold (an earlier version) relaxed within
    the 3 cm rule by itself in 6 of 10 starts, and a crease between rows or askew is drawn to the
    nearest row within a second (to the middle one, i.e. success, from about 1.5 cm)."""
    (x_lo, x_hi), y_half, _ = TOWEL_INITS["default"]
    off = np.array([env.spec_task.x_sign * rng.uniform(x_lo, x_hi), rng.uniform(-y_half, y_half)])
    yaw = rng.uniform(-MISFOLD_YAW, MISFOLD_YAW)
    crease = rng.choice([-1.0, 1.0]) * env.towel_config.spacing  # > 0: the near edge laid short
    env.towel.place(env.data, off, float(yaw), flap=(-np.pi / 2, float(crease)))


FAILURE_STATES: dict[str, Callable[[TowelFoldEnv, np.random.Generator], None]] = {
    "corner_slipped": _corner_slipped, "one_corner_held": _one_corner_held, "towel_twisted": _towel_twisted,
    "fold_misaligned": _fold_misaligned}
