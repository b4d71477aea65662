"""handover_bin / handover_bin_mirrored (long horizon): three cubes, each picked by the picker, handed
over, and dropped by the receiver into a bin on its side.

Stages, per cube k (0, 1, 2): stage 2k pick and hand over, stage 2k+1 carry to the bin and release
(6 stages). Built on transfer_cube: the same hand-over expert, two of its failure states.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from chi0.sim.expert import CLOSED, OPEN, ArmPlan, rot_z
from chi0.sim.failures import open_gripper, place, ring, run_expert_until
from chi0.sim.family import RIGID_MIRROR, TaskFamily, objects_off_table, rigid_state_names
from chi0.sim.ik import rot_error
from chi0.sim.model import ArmIndex, ObjectIndex, load_model, normalize_gripper
from chi0.sim.scoring import Facts, Rubric, SceneReader
from chi0.sim.spec import TaskSpec, task_pair
from chi0.sim.tasks.transfer_cube import (
    CUBE_REST_Z,
    MEET,
    TransferCubeEnv,
    TransferCubeExpert,
    cube_rotated,
    missed_grasp,
)

# the bin (receiver side, ORIGINAL frame: x < 0): inner half sizes, wall height/thickness
BIN_CENTER = np.array([-0.19, 0.5])
BIN_HALF = np.array([0.075, 0.12])
BIN_WALL_H = 0.04
BIN_WALL_T = 0.008
BIN_FLOOR_T = 0.004
BIN_CUBES = ("box", "box2", "box3")  # in the order the expert bins them
BIN_CARRY_Z = 0.14  # the cube's height when carried over the bin
BIN_DROP_Z = 0.075  # and when the receiver lets go (its bottom just above the walls)
BIN_LOWER_SPEED = 0.04  # m/s: lowered in gently
# where the 1st, 2nd, 3rd cube go in the bin: (toward the picker, along y) from its centre, 7.5 cm apart
BIN_DROP_SPOTS = ((0.0, -0.075), (0.0, 0.075), (0.0, 0.0))
BIN_CARRY_SPEED = 0.15  # m/s: a cube held by its sides swings if carried faster
MIN_OBJECT_GAP = 0.08  # centres of sampled cubes at least this far apart (resampled otherwise)
_CLEAR = 0.07  # a displaced cube is put at least this far from the other cubes

# per cube k = 1..3 (counted in binning order): the picker grasps it, hands it over, it lies in the bin
MILESTONES = {"grasp_1": 10, "handover_1": 10, "binned_1": 13, "grasp_2": 10, "handover_2": 10,
              "binned_2": 13, "grasp_3": 10, "handover_3": 10, "binned_3": 14}
# three cubes in a triangle >= 10 cm apart; the one nearest the picker is binned first
REGIONS = {"box": {"default": (0.15, 0.21, 0.47, 0.53), "wide": (0.13, 0.23, 0.45, 0.55),
                   "ood": (0.11, 0.25, 0.43, 0.57)},
           "box2": {"default": (0.02, 0.08, 0.36, 0.42), "wide": (0.0, 0.1, 0.34, 0.44),
                    "ood": (-0.02, 0.12, 0.32, 0.46)},
           "box3": {"default": (0.02, 0.08, 0.58, 0.64), "wide": (0.0, 0.1, 0.56, 0.66),
                    "ood": (-0.02, 0.12, 0.54, 0.68)}}

SPECS = task_pair(
    "handover_bin", roles={"picker": "right", "receiver": "left"}, milestones=MILESTONES,
    prompts=("Pick up each cube with the right arm, hand it over to the left arm, and drop it in the bin.",
             "Pick up each cube with the left arm, hand it over to the right arm, and drop it in the bin."),
    objects=BIN_CUBES, num_stages=6, max_steps=2250, operator_max_steps=3000, nominal_stage_steps=(150, 160, 250, 160, 250, 160),
    regions=REGIONS, rest_z=dict.fromkeys(BIN_CUBES, CUBE_REST_Z), min_object_gap=MIN_OBJECT_GAP)


# ----------------------------------------------------------------------------- scene
_CUBE_COLOURS = {"box2": [0.1, 0.3, 1.0, 1.0], "box3": [0.1, 0.8, 0.2, 1.0]}


def add_bin_scene(spec: mujoco.MjSpec, x_sign: float) -> None:
    """handover_bin: gym-aloha's transfer-cube scene plus two more cubes (same size, mass and contact
    parameters as its red one) and an open bin (floor plate + four walls) on the receiver's side.
    The bin is static, at x_sign × the original task's position (the mirrored task has it at -x)."""
    red = spec.geom("red_box")
    for name, rgba in _CUBE_COLOURS.items():
        body = spec.worldbody.add_body(name=name, pos=[0.0, 0.5, 0.05])
        body.add_freejoint(name=f"{name}_joint")
        body.mass = 0.05
        body.inertia = [0.002, 0.002, 0.002]
        body.ipos = [0.0, 0.0, 0.0]  # (left unset it copies the body position: an off-centre mass)
        body.explicitinertial = True
        body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, 0.02], rgba=rgba,
                      condim=red.condim, solimp=red.solimp, solref=red.solref, friction=red.friction)
    joint = spec.joint("red_box_joint")
    for name in _CUBE_COLOURS:
        spec.joint(f"{name}_joint").frictionloss = joint.frictionloss
    hx, hy = BIN_HALF
    t, h = BIN_WALL_T, BIN_WALL_H
    bin_body = spec.worldbody.add_body(name="bin", pos=[x_sign * BIN_CENTER[0], BIN_CENTER[1], 0.0])
    grey = [0.55, 0.45, 0.35, 1.0]
    parts = {"bin_floor": ([0, 0, BIN_FLOOR_T / 2], [hx + t, hy + t, BIN_FLOOR_T / 2]),
             "bin_wall_xn": ([-hx - t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
             "bin_wall_xp": ([hx + t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
             "bin_wall_yn": ([0, -hy - t / 2, h / 2], [hx, t / 2, h / 2]),
             "bin_wall_yp": ([0, hy + t / 2, h / 2], [hx, t / 2, h / 2])}
    for name, (pos, size) in parts.items():
        bin_body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, rgba=grey)
    for key in list(spec.keys):  # gym-aloha's keyframe has the one-cube qpos size
        spec.delete(key)


class BinReader(SceneReader):
    """Adds which cubes rest inside the bin, untouched (`Facts.in_bin`)."""

    def __init__(self, model: mujoco.MjModel, spec: TaskSpec, arms: dict[str, ArmIndex],
                 objects: dict[str, ObjectIndex]) -> None:
        super().__init__(model, spec, arms, objects)
        self.bin_body = model.body("bin").id

    def finish(self, data: mujoco.MjData, facts: Facts) -> None:
        centre = data.xpos[self.bin_body][:2]
        for o in self.obj_names:
            pos = data.xpos[self.objects[o].body]
            # resting, or leaning on a wall
            inside = bool(np.all(np.abs(pos[:2] - centre) < BIN_HALF + BIN_WALL_T) and pos[2] < BIN_FLOOR_T + 0.05)
            facts.in_bin[o] = inside and not any(facts.touch[(s, o)] for s in self.side_names)


class HandoverBinEnv(TransferCubeEnv):
    """gym-aloha's transfer-cube scene with two more cubes and the bin (`add_bin_scene`)."""

    reader_class = BinReader

    def _load_model(self) -> mujoco.MjModel:
        return load_model(self.scene, edit=lambda spec: add_bin_scene(spec, x_sign=self.spec_task.x_sign))


# ----------------------------------------------------------------------------- rubric
def conditions(spec: TaskSpec, f: Facts) -> dict[str, bool]:
    """Per cube k = 1..3, counted by how many cubes are already in the bin (n): grasp_k / handover_k
    happen while n == k - 1; binned_k holds once n >= k."""
    p, r = spec.roles["picker"], spec.roles["receiver"]
    n = f.binned()
    loose = [o for o in spec.objects if not f.in_bin[o]]
    picker_grasps = any(f.grasp[(p, o)] for o in loose)
    handing = any(f.grasp[(r, o)] and not f.on_table[o] and f.touch[(p, o)] for o in loose)
    cond = {}
    for k in range(1, len(spec.objects) + 1):
        cond[f"grasp_{k}"] = n == k - 1 and picker_grasps
        cond[f"handover_{k}"] = n == k - 1 and handing
        cond[f"binned_{k}"] = n >= k
    return cond


def stage(spec: TaskSpec, f: Facts) -> int:
    """2n while the next cube is picked and handed over, 2n+1 while the receiver alone carries it to
    the bin (n cubes already binned); the last stage once all are in."""
    p, r = spec.roles["picker"], spec.roles["receiver"]
    n = f.binned()
    carrying = any(f.grasp[(r, o)] and f.lifted[o] and not f.touch[(p, o)] for o in spec.objects if not f.in_bin[o])
    return min(2 * n + int(carrying), spec.num_stages - 1)


RUBRIC = Rubric(conditions, stage, goal="binned_3", prerequisites={f"binned_{k}": f"handover_{k}" for k in (1, 2, 3)})


# ----------------------------------------------------------------------------- expert
class HandoverBinExpert(TransferCubeExpert):
    """handover_bin: hand the cubes over one at a time (nearest the picker first) as in transfer_cube;
    the receiver carries each to above the bin and lets go, then comes back for the next."""

    def current_object(self) -> str:
        f = self.facts()
        return next((o for o in self.spec.objects if not f.in_bin[o]), self.spec.objects[-1])

    # per cube: stage 2n is picking AND handing over; 2n+1 starts when the receiver holds it alone
    handover_stage = 0

    def stage_offset(self) -> int:
        return min(2 * self.facts().binned(), self.spec.num_stages - 2)

    def receiver_holds(self, obj: str) -> bool:
        """Carried to the bin, the cube may lose one pad's contact for a step: keep the phase."""
        r = self.spec.roles["receiver"]
        return self.facts().grasp[(r, obj)] or (self.phase in ("to_bin", "lower", "release_in_bin")
                                                 and self.holding(r, obj))

    def _bin_centre(self) -> np.ndarray:
        return self.env.data.xpos[self.env.reader.bin_body].copy()

    def _over_bin(self, obj: str) -> bool:
        pos, _ = self.obj_pose(obj)
        return bool(np.all(np.abs(pos[:2] - self._bin_centre()[:2]) < BIN_HALF - 0.015))

    def plan(self) -> dict[str, ArmPlan]:
        f = self.facts()
        p, r = self.spec.roles["picker"], self.spec.roles["receiver"]
        s = self.spec.x_sign
        if f.binned() == len(self.spec.objects):
            self._set_stage(1)
            self.phase = "done"
            return {p: ArmPlan(MEET + np.array([s * 0.15, 0.0, 0.05]), self.picker_rot(), OPEN),
                    r: ArmPlan(MEET + np.array([-s * 0.15, 0.0, 0.05]), self.receiver_rot(), OPEN)}
        obj = self.current_object()
        if self._over_bin(obj) and not self.receiver_holds(obj) and not f.grasp[(p, obj)]:
            # released over the bin: the receiver stays open where it is until the cube is clear of
            # its fingers (moving off earlier drags the cube along), then goes back to wait
            self._set_stage(1)
            self.phase = "settle"
            opened = normalize_gripper(self.env.data.qpos[self.ctl[r].arm.finger_qpos[0]]) > 0.85
            r_plan = ArmPlan(self.ctl[r].ref_pos.copy(), self.ctl[r].ref_rot.copy(), OPEN)
            if opened and not f.touch[(r, obj)]:
                r_plan = ArmPlan(MEET + np.array([-s * 0.12, 0.0, -0.02]), self.receiver_rot(), OPEN)
                # Lowering a cube onto the bin floor blocks the arm and winds the sag integral up to
                # its limit; cleared, it re-learns the sag on the way back (else the next hand-over
                # approach stalls ~3 cm short, outside the integral's capture range).
                self.ctl[r].bias = np.zeros(3)
            return {p: ArmPlan(MEET + np.array([s * 0.15, 0.0, 0.05]), self.picker_rot(), OPEN), r: r_plan}
        return super().plan()

    def after_handover(self, obj: str) -> dict[str, ArmPlan]:
        p, r = self.spec.roles["picker"], self.spec.roles["receiver"]
        s = self.spec.x_sign
        self._set_stage(1)
        cr = self.ctl[r]
        tcp, tcp_rot = cr.measured()
        cube, _ = self.obj_pose(obj)
        # each cube gets its own spot along the bin (no stacking); carried high, then lowered in
        dx, dy = BIN_DROP_SPOTS[min(self.facts().binned(), len(BIN_DROP_SPOTS) - 1)]
        above = self._bin_centre() + np.array([s * dx, dy, BIN_CARRY_Z])
        low = self._bin_centre() + np.array([s * dx, dy, BIN_DROP_Z])
        # Roll the hand so the fingers close horizontally: opened, they let the cube fall straight
        # down instead of leaving it lying on the lower finger.
        level = self.task_rot(rot_z(0.0))
        rolled = float(np.linalg.norm(rot_error(level, tcp_rot))) < 0.15
        over = rolled and float(np.linalg.norm((cube - above)[:2])) < 0.015
        if self.phase == "release_in_bin" or (self.phase == "lower" and abs(cube[2] - low[2]) < 0.008):
            self.phase = "release_in_bin"  # once opening, keep opening
            target, grip, speed = low, OPEN, 0.02
        elif self.phase == "lower" or (over and abs(cube[2] - above[2]) < 0.02):
            self.phase = "lower"
            target, grip, speed = low, CLOSED, BIN_LOWER_SPEED
        else:
            self.phase = "to_bin"
            target, grip, speed = above, CLOSED, BIN_CARRY_SPEED
        goal = target - (cube - tcp)  # steer the cube, not the TCP
        return {p: ArmPlan(MEET + np.array([s * 0.15, 0.0, 0.05]), self.picker_rot(), OPEN),
                r: ArmPlan(goal, level, grip, speed=speed, ang_speed=1.0)}


# ----------------------------------------------------------------------------- failure states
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
    run_expert_until(env, lambda ex: ex.holding(p, "box") and env.data.xpos[env.objects["box"].body][2] > 0.09)
    open_gripper(env, p)
    start = env.data.xpos[env.objects["box"].body][:2].copy()

    def draw() -> np.ndarray:
        xy = start + ring(rng, 0.03, 0.07)
        xy[0] = np.clip(xy[0] * s, 0.0, 0.24) * s
        return xy
    place(env, "box", _clear_xy(env, "box", draw), rng.uniform(-np.pi / 4, np.pi / 4))


def _carry_dropped(env, rng) -> None:
    """The receiver lost the cube on the way to the bin: it lies near the middle of the table."""
    r = env.spec_task.roles["receiver"]
    s = env.spec_task.x_sign
    run_expert_until(env, lambda ex: ex.phase == "to_bin")
    open_gripper(env, r)
    xy = _clear_xy(env, "box", lambda: np.array([s * rng.uniform(0.0, 0.07), 0.5 + rng.uniform(-0.03, 0.03)]))
    place(env, "box", xy, rng.uniform(-np.pi / 4, np.pi / 4))


def _second_cube_pushed(env, rng) -> None:
    s = env.spec_task.x_sign
    xy = _clear_xy(env, "box2", lambda: np.array([s * rng.uniform(0.0, 0.12), rng.uniform(0.3, 0.34)]))
    place(env, "box2", xy, rng.uniform(-0.3, 0.3))


FAILURE_STATES = {"cube_dropped": _bin_cube_dropped, "missed_grasp": missed_grasp, "cube_rotated": cube_rotated,
                  "carry_dropped": _carry_dropped, "second_cube_pushed": _second_cube_pushed}

FAMILY = TaskFamily(
    name="handover_bin", specs=SPECS, env_class=HandoverBinEnv, expert=HandoverBinExpert,
    failure_states=FAILURE_STATES, state_names=rigid_state_names(BIN_CUBES), mirror=RIGID_MIRROR,
    stages=tuple(f"{what} cube {k}" for k in (1, 2, 3) for what in ("pick and hand over", "bin")), rubric=RUBRIC,
    hopeless=objects_off_table)
