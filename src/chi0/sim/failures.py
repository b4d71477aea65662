"""Designed failure states to reset into (heuristic DAgger: start where policies fail).

Some are initial-state changes (an object rotated or pushed out of the usual region); the
others are reached by running the expert to the moment the failure happens in deployment
(the cube lifted, the grasp closing) and then applying it (open the gripper and drop the
object beside it, shift the object so the grasp misses or lands off-centre). All draws use
the environment's seeded generator, so `reset(seed=s, options={"failure_state": name})` is
reproducible.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from chi0.sim.expert import make_expert
from chi0.sim.model import GRIPPER_POS_OPEN
from chi0.sim.perturb import Perturbations
from chi0.sim.tasks import REST_Z, yaw_quat

FAILURE_STATES: dict[str, tuple[str, ...]] = {
    "transfer_cube": ("cube_dropped", "missed_grasp", "cube_rotated", "handover_dropped", "cube_pushed_away"),
    "insertion": ("peg_dropped", "socket_dropped", "peg_rotated", "socket_pushed_away", "misaligned_grasp"),
}
FAILURE_STATES["handover_bin"] = ("cube_dropped", "missed_grasp", "cube_rotated", "carry_dropped",
                                  "second_cube_pushed")
FAILURE_STATES["transfer_cube_mirrored"] = FAILURE_STATES["transfer_cube"]
FAILURE_STATES["insertion_mirrored"] = FAILURE_STATES["insertion"]
FAILURE_STATES["handover_bin_mirrored"] = FAILURE_STATES["handover_bin"]
FAILURE_STATES["towel_fold"] = FAILURE_STATES["towel_fold_mirrored"] = (
    "corner_slipped", "one_corner_held", "towel_twisted", "fold_misaligned")  # chi0.sim.towel_failures

_REST = REST_Z
_CLEAR = 0.07  # handover_bin: a displaced cube is put at least this far from the other cubes
_MAX_PREFIX = 400


def _place(env, obj: str, xy: np.ndarray, yaw: float) -> None:
    ob = env.objects[obj]
    env.data.qpos[ob.qpos:ob.qpos + 3] = [xy[0], xy[1], _REST[obj]]
    env.data.qpos[ob.qpos + 3:ob.qpos + 7] = yaw_quat(yaw)
    env.data.qvel[ob.dof:ob.dof + 6] = 0.0


def _open_gripper(env, side: str) -> None:
    arm = env.arms[side]
    env.data.qpos[arm.finger_qpos[0]] = GRIPPER_POS_OPEN - 0.001
    env.data.qpos[arm.finger_qpos[1]] = -(GRIPPER_POS_OPEN - 0.001)
    env.data.qvel[arm.dof[-1] + 1: arm.dof[-1] + 3] = 0.0
    env.data.ctrl[arm.ctrl[6]] = GRIPPER_POS_OPEN
    env.data.ctrl[arm.ctrl[7]] = -GRIPPER_POS_OPEN


def _run_expert_until(env, done: Callable[[object], bool], expert: object | None = None,
                      max_prefix: int = _MAX_PREFIX) -> object:
    """Step the expert (no perturbations) until `done(expert)`; the steps are not part of the episode.
    `expert`: carry on with this one (its memory intact) instead of a fresh one."""
    saved = env.perturbations
    env.perturbations = Perturbations()
    try:
        env.facts = env.reader.read(env.data)
        expert = expert or make_expert(env)
        for _ in range(max_prefix):
            if done(expert):
                return expert
            env.step(expert.act())
        raise RuntimeError(f"{env.task}: the expert did not reach the failure point within {max_prefix} steps")
    finally:
        env.perturbations = saved


def _ring(rng: np.random.Generator, lo: float, hi: float) -> np.ndarray:
    ang = rng.uniform(0, 2 * np.pi)
    return rng.uniform(lo, hi) * np.array([np.cos(ang), np.sin(ang)])


def _far_xy(rng: np.random.Generator, s: float, x_rng: tuple[float, float], y_mid: float = 0.5) -> np.ndarray:
    """A spot outside the default region: beyond its x range or y range."""
    if rng.random() < 0.5:
        x = rng.uniform(*x_rng)
        y = rng.uniform(0.4, 0.6)
    else:
        x = rng.uniform(min(x_rng[0], 0.0 + 0.02), x_rng[1] - 0.06)
        y = y_mid + rng.choice([-1, 1]) * rng.uniform(0.11, 0.15)
    return np.array([x * s, y])


# ----------------------------------------------------------------------------- transfer_cube
def _cube_dropped(env, rng) -> None:
    p = env.spec_task.roles["picker"]
    _run_expert_until(env, lambda ex: ex.holding(p, "box") and env.data.xpos[env.objects["box"].body][2] > 0.09)
    _open_gripper(env, p)
    xy = env.data.xpos[env.objects["box"].body][:2] + _ring(rng, 0.03, 0.07)
    xy[0] = np.clip(xy[0] * env.spec_task.x_sign, -0.02, 0.24) * env.spec_task.x_sign
    _place(env, "box", xy, rng.uniform(-np.pi / 4, np.pi / 4))


def _missed_grasp(env, rng) -> None:
    p = env.spec_task.roles["picker"]
    _run_expert_until(env, lambda ex: ex.closing[p] >= 1)
    xy = env.data.xpos[env.objects["box"].body][:2] + _ring(rng, 0.045, 0.06)
    _place(env, "box", xy, 0.0)


def _cube_rotated(env, rng) -> None:
    xy = env.data.xpos[env.objects["box"].body][:2].copy()
    _place(env, "box", xy, rng.choice([-1, 1]) * rng.uniform(np.deg2rad(20), np.deg2rad(44)))


def _handover_dropped(env, rng) -> None:
    p = env.spec_task.roles["picker"]
    _run_expert_until(env, lambda ex: ex.phase == "receive")
    _open_gripper(env, p)
    s = env.spec_task.x_sign
    xy = np.array([s * rng.uniform(0.0, 0.08), 0.5 + rng.uniform(-0.06, 0.06)])
    _place(env, "box", xy, rng.uniform(-np.pi / 4, np.pi / 4))


def _cube_pushed_away(env, rng) -> None:
    _place(env, "box", _far_xy(rng, env.spec_task.x_sign, (0.21, 0.26)), rng.uniform(-0.3, 0.3))


# ----------------------------------------------------------------------------- handover_bin
def _clear_xy(env, obj: str, draw: Callable[[], np.ndarray]) -> np.ndarray:
    """A spot from `draw()` at least _CLEAR from every other cube (the first of 50 draws that is)."""
    others = [env.data.xpos[ob.body][:2].copy() for name, ob in env.objects.items() if name != obj]
    for _ in range(50):
        xy = draw()
        if all(np.linalg.norm(xy - o) >= _CLEAR for o in others):
            return xy
    raise RuntimeError(f"{env.task}: no free spot for {obj} in the failure state")


def _bin_cube_dropped(env, rng) -> None:
    p = env.spec_task.roles["picker"]
    s = env.spec_task.x_sign
    _run_expert_until(env, lambda ex: ex.holding(p, "box") and env.data.xpos[env.objects["box"].body][2] > 0.09)
    _open_gripper(env, p)
    start = env.data.xpos[env.objects["box"].body][:2].copy()

    def draw() -> np.ndarray:
        xy = start + _ring(rng, 0.03, 0.07)
        xy[0] = np.clip(xy[0] * s, 0.0, 0.24) * s
        return xy
    _place(env, "box", _clear_xy(env, "box", draw), rng.uniform(-np.pi / 4, np.pi / 4))


def _carry_dropped(env, rng) -> None:
    """The receiver lost the cube on the way to the bin: it lies near the middle of the table."""
    r = env.spec_task.roles["receiver"]
    s = env.spec_task.x_sign
    _run_expert_until(env, lambda ex: ex.phase == "to_bin")
    _open_gripper(env, r)
    xy = _clear_xy(env, "box", lambda: np.array([s * rng.uniform(0.0, 0.07), 0.5 + rng.uniform(-0.03, 0.03)]))
    _place(env, "box", xy, rng.uniform(-np.pi / 4, np.pi / 4))


def _second_cube_pushed(env, rng) -> None:
    s = env.spec_task.x_sign
    xy = _clear_xy(env, "box2", lambda: np.array([s * rng.uniform(0.0, 0.12), rng.uniform(0.3, 0.34)]))
    _place(env, "box2", xy, rng.uniform(-0.3, 0.3))


# ----------------------------------------------------------------------------- insertion
def _obj_dropped(obj: str) -> Callable:
    def apply(env, rng) -> None:
        side = env.spec_task.roles[obj]
        _run_expert_until(env, lambda ex: ex.phase in ("align", "insert", "realign"))
        _open_gripper(env, side)
        s = env.spec_task.x_sign * (1 if obj == "peg" else -1)
        xy = env.data.xpos[env.objects[obj].body][:2] + _ring(rng, 0.02, 0.05)
        xy[0] = s * np.clip(s * xy[0], 0.05, 0.22)
        xy[1] = np.clip(xy[1], 0.38, 0.62)
        _place(env, obj, xy, rng.uniform(-0.5, 0.5))
    return apply


def _peg_rotated(env, rng) -> None:
    xy = env.data.xpos[env.objects["peg"].body][:2].copy()
    _place(env, "peg", xy, rng.choice([-1, 1]) * rng.uniform(np.deg2rad(25), np.deg2rad(45)))


def _socket_pushed_away(env, rng) -> None:
    s = -env.spec_task.x_sign
    if rng.random() < 0.5:
        xy = np.array([s * rng.uniform(0.21, 0.25), rng.uniform(0.4, 0.6)])
    else:
        xy = np.array([s * rng.uniform(0.1, 0.2), 0.5 + rng.choice([-1, 1]) * rng.uniform(0.11, 0.14)])
    _place(env, "socket", xy, rng.uniform(-0.3, 0.3))


def _misaligned_grasp(env, rng) -> None:
    pa = env.spec_task.roles["peg"]
    _run_expert_until(env, lambda ex: ex.closing[pa] >= 1)
    ob = env.objects["peg"]
    axis = env.data.xmat[ob.body].reshape(3, 3)[:, 0]
    env.data.qpos[ob.qpos:ob.qpos + 2] += axis[:2] * rng.choice([-1, 1]) * rng.uniform(0.02, 0.035)
    env.data.qvel[ob.dof:ob.dof + 6] = 0.0


_APPLY: dict[str, dict[str, Callable]] = {
    "transfer_cube": {"cube_dropped": _cube_dropped, "missed_grasp": _missed_grasp, "cube_rotated": _cube_rotated,
                      "handover_dropped": _handover_dropped, "cube_pushed_away": _cube_pushed_away},
    "handover_bin": {"cube_dropped": _bin_cube_dropped, "missed_grasp": _missed_grasp,
                     "cube_rotated": _cube_rotated, "carry_dropped": _carry_dropped,
                     "second_cube_pushed": _second_cube_pushed},
    "insertion": {"peg_dropped": _obj_dropped("peg"), "socket_dropped": _obj_dropped("socket"),
                  "peg_rotated": _peg_rotated, "socket_pushed_away": _socket_pushed_away,
                  "misaligned_grasp": _misaligned_grasp},
}


def apply_failure_state(env, name: str, rng: np.random.Generator) -> None:
    """Put `env` (freshly reset to a sampled initial state) into failure state `name`."""
    names = FAILURE_STATES[env.task]
    if name not in names:
        raise KeyError(f"unknown failure state {name!r} for task {env.task}; expected one of {', '.join(names)}")
    if env.spec_task.base == "towel_fold":
        from chi0.sim.towel_failures import TOWEL_APPLY  # cycle broken on purpose: it runs the towel expert

        TOWEL_APPLY[name](env, rng)
    else:
        _APPLY[env.spec_task.base][name](env, rng)
    mujoco.mj_forward(env.model, env.data)
