"""towel_fold's designed failure states (heuristic DAgger: start where fold policies fail).

Each is reached by running the scripted expert to the moment the failure happens in deployment
and then applying it, or (towel_twisted) by changing the initial state. All draws use the env's
seeded generator, so `reset(seed=s, options={"failure_state": name})` is reproducible.

- corner_slipped: during the fold carry, one gripper lets its corner go in mid-air.
- one_corner_held: early in the lift, one corner comes loose; the other arm still holds its own.
- towel_twisted: the flat towel lies turned by 25-40° (either way) and shifted.
- fold_misaligned: the fold was laid 4-7 cm off the far corners and released.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from chi0.sim.failures import _run_expert_until as run_expert_until
from chi0.sim.model import ARM_SIDES, GRIPPER_POS_OPEN
from chi0.sim.towel_env import TOWEL_INITS, TowelFoldEnv
from chi0.sim.towel_expert import TowelFoldExpert

MAX_PREFIX = 1600
TWIST = (np.deg2rad(25), np.deg2rad(40))
MISALIGN = (0.04, 0.07)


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
    """Fold cleanly, let go, then shear the folded-over half along the crease so its corners lie
    4-7 cm off their partners (the towel drags along with a carried edge, so aiming the carry off
    target does not misalign it: the lower half follows the crease)."""
    ex = _run_expert_until(env, lambda ex: len(ex.target) == 2 or bool(ex.lay["left"] or ex.lay["right"]))
    _run_expert_until(env, lambda ex: all(p is None for p in env.facts.pins.values()), ex)
    t = env.towel
    own = [t.corner_ids[c] for c in ex.edge]
    centre = np.asarray(env.towel_config.centre)
    rest = t.rest[:, :2] - centre
    axis = rest[own].mean(0)  # from the crease toward the carried edge, in the rest frame
    axis /= np.linalg.norm(axis)
    depth = rest @ axis  # > 0 on the folded-over half, 0 on the crease row
    half = env.towel_config.size / 2
    v = t.verts(env.data)
    along = np.array([-axis[1], axis[0]])  # the crease direction, in the rest frame
    cur = v[own[1], :2] - v[own[0], :2]  # ... and now (the towel may have turned)
    along = along if float(np.dot(cur, along)) >= 0 else -along
    shift = rng.choice([-1.0, 1.0]) * rng.uniform(*MISALIGN)
    q = env.data.qpos[t.qpos_slice].reshape(-1, 3).copy()
    frac = np.clip(depth / half, 0.0, 1.0)
    q[:, :2] += shift * frac[:, None] * along[None, :]
    env.data.qpos[t.qpos_slice] = q.reshape(-1)
    env.data.qvel[t.dof_slice] = 0.0


TOWEL_APPLY: dict[str, Callable[[TowelFoldEnv, np.random.Generator], None]] = {
    "corner_slipped": _corner_slipped, "one_corner_held": _one_corner_held, "towel_twisted": _towel_twisted,
    "fold_misaligned": _fold_misaligned}
