"""The base of the closed-loop scripted experts that act from ANY state (each family subclasses it).

Each call to `act()` reads the scene (object poses, contacts, gripper openings), chooses the
phase that fits it (reach, grasp, lift, hand over / align, insert, re-grasp after a drop),
moves a tool-centre-point reference toward that phase's waypoint at a bounded speed, and
turns it into joint targets with damped-least-squares IK on the MuJoCo model. A slow integral
term on the measured TCP error removes the steady sag of the position actuators. The only
memory kept between calls is what a person would also keep (how long the gripper has been
closing, the reference pose); all of it is re-validated against the scene each step, so the
expert may take over mid-episode (DAgger corrections, failure-state starts).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from chi0.sim.env import AlohaSimEnv
from chi0.sim.ik import ArmIK, rot_error
from chi0.sim.model import ARM_SIDES, CONTROL_HZ, ArmIndex, normalize_gripper, tcp_pose
from chi0.sim.scoring import Facts

DT = 1.0 / CONTROL_HZ
OPEN, CLOSED = 1.0, 0.0
PICK_PITCH = np.deg2rad(60.0)
LOW_PITCH = np.deg2rad(80.0)  # near-vertical for the flat peg and socket
STEEP_PITCH = np.deg2rad(85.0)  # for objects rotated away from the arm's heading


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def axis_angle_mat(v: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


MIRROR_X = np.diag([-1.0, 1.0, 1.0])
"""The reflection through the plane x = 0 between the two arms (world frame): chi0's mirror."""
GRIPPER_LATERAL_FLIP = np.diag([1.0, -1.0, 1.0])
"""Reverses the gripper frame's local y, the axis normal to the arm's plane of symmetry (the plane of
chi0.sim.mirror's probe points): a reflected gripper frame has it reversed, so it stays right-handed."""


def mirror_rot(rot: np.ndarray) -> np.ndarray:
    """The mirror image through x = 0 of a gripper orientation (3×3): `MIRROR_X · rot · GRIPPER_LATERAL_FLIP`.

    It is the rotation-space form of the joint sign map of chi0.sim.mirror: if one arm's joints `q` put
    its gripper at `rot`, the other arm's joints `signs · q` put its gripper at `mirror_rot(rot)`
    (tests/sim/test_mirrored_expert.py checks this on the MuJoCo model). Because damped-least-squares IK,
    the reference stepping and the integral sag terms all commute with the reflection, an expert whose
    orientation targets are the mirror images of the original's moves the joints the mirror way."""
    return MIRROR_X @ rot @ GRIPPER_LATERAL_FLIP


def yaw_of(mat: np.ndarray) -> float:
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


def nearest_angle(base: float, period: float, target: float) -> float:
    """The angle base + k·period closest to `target`."""
    k = np.round((target - base) / period)
    return base + k * period


@dataclass
class ArmPlan:
    """One control step's wish for one arm."""

    pos: np.ndarray
    rot: np.ndarray
    gripper: float
    speed: float = 0.35  # m/s of the reference
    ang_speed: float = 2.0  # rad/s


class ArmController:
    """Reference pose + integral sag compensation + IK for one arm."""

    def __init__(self, env: AlohaSimEnv, side: str) -> None:
        self.env = env
        self.side = side
        self.arm: ArmIndex = env.arms[side]
        self.ik = ArmIK(env.model, self.arm)
        self.sync()

    def sync(self) -> None:
        """Adopt the environment's current command as the reference (take over from anyone)."""
        d = self.env.data
        self.q_cmd = d.ctrl[self.arm.ctrl[:6]].copy()
        self.ref_pos, self.ref_rot = self.ik.fk(self.q_cmd)
        self.bias = np.zeros(3)
        self.bias_rot = np.zeros(3)
        self.gripper = float(normalize_gripper(d.ctrl[self.arm.ctrl[6]]))

    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        return tcp_pose(self.env.data, self.arm)

    def step(self, plan: ArmPlan, speed_scale: float = 1.0) -> np.ndarray:
        """One control step toward `plan`; `speed_scale` stretches the plan in time (an operator's pace)."""
        dp = plan.pos - self.ref_pos
        n = float(np.linalg.norm(dp))
        max_d = plan.speed * speed_scale * DT
        self.ref_pos = self.ref_pos + (dp if n <= max_d else dp * (max_d / n))
        er = rot_error(plan.rot, self.ref_rot)
        th = float(np.linalg.norm(er))
        max_a = plan.ang_speed * speed_scale * DT
        if th > max_a:
            er = er * (max_a / th)
        self.ref_rot = axis_angle_mat(er) @ self.ref_rot
        meas_pos, meas_rot = self.measured()
        # Integrate the steady tracking error (gravity sag of the stiff-less wrist actuators) only
        # near the reference, not while it moves away.
        err = self.ref_pos - meas_pos
        if np.linalg.norm(err) < 0.03:
            self.bias = np.clip(self.bias + 0.08 * err, -0.03, 0.03)
        err_r = rot_error(self.ref_rot, meas_rot)
        if np.linalg.norm(err_r) < 0.35:
            self.bias_rot = self.bias_rot + 0.08 * err_r
            n_b = float(np.linalg.norm(self.bias_rot))
            if n_b > 0.4:
                self.bias_rot *= 0.4 / n_b
        cmd_rot = axis_angle_mat(self.bias_rot) @ self.ref_rot
        self.q_cmd = self.ik.solve(self.q_cmd, self.ref_pos + self.bias, cmd_rot)
        g = float(np.clip(plan.gripper, 0.0, 1.0))
        # Grippers move at a bounded rate like the real ones (full stroke in ~0.3 s).
        step = 0.07 * speed_scale
        self.gripper += float(np.clip(g - self.gripper, -step, step))
        return np.r_[self.q_cmd, self.gripper]


class Expert(abc.ABC):
    """Base: holds per-arm controllers and the stage the expert believes it is in."""

    def __init__(self, env: AlohaSimEnv) -> None:
        self.env = env
        self.spec = env.spec_task
        self.ctl = {side: ArmController(env, side) for side in ARM_SIDES}
        self.closing = {side: 0 for side in ARM_SIDES}
        self.stage = 0
        self._stage_steps = 0
        self.phase = "start"
        # Operator hooks (chi0.sim.operators): the pace of the plan, and a callable giving the
        # horizontal error of each new grasp approach. The flawless expert keeps 1.0 and none.
        self.speed_scale = 1.0
        self.approach_error: Callable[[str], np.ndarray] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the reference (call after env.reset or when taking over mid-episode)."""
        for c in self.ctl.values():
            c.sync()
        self.closing = {side: 0 for side in ARM_SIDES}
        self.approach_offset = {side: np.zeros(2) for side in ARM_SIDES}
        self._approaching = {side: False for side in ARM_SIDES}
        self.stage = 0
        self._stage_steps = 0
        self._t = 0
        self._last_hold: dict[tuple[str, str], int] = {}

    @property
    def stage_progress(self) -> float:
        s = self.spec.num_stages
        nominal = self.spec.nominal_stage_steps[self.stage]
        return self.stage / s + min(self._stage_steps / nominal, 0.99) / s

    def _set_stage(self, st: int) -> None:
        if st == self.stage:
            self._stage_steps += 1
        else:
            self.stage, self._stage_steps = st, 0

    def task_rot(self, rot: np.ndarray) -> np.ndarray:
        """A fixed orientation target written for the ORIGINAL task, as this task needs it: `rot` itself in
        the original, its mirror image (`mirror_rot`) in the mirrored task. Every target a family fixes
        (rather than derives from the scene, which mirrors by itself) goes through here, so the mirrored
        task's expert is the geometric mirror of the original's (what mirror augmentation of the original
        demonstrations shows), not merely another solution: a policy pretrained on the mirrored task and
        trained on mirrored demonstrations then learns one hand pose per prompt (issue 25 §5)."""
        return mirror_rot(rot) if self.spec.mirrored else rot

    def facts(self) -> Facts:
        f = self.env.facts
        if f is None:
            f = self.env.reader.read(self.env.data)
        return f

    def holding(self, side: str, obj: str) -> bool:
        """The arm holds `obj` off the table. A closed gripper still touching it counts, and so
        does a closed gripper that held it within the last few steps while it is still in the
        air: contacts flicker for a step, and the phase must not."""
        f = self.facts()
        key = (side, obj)
        if not f.lifted[obj] or (self.ctl[side].gripper > 0.5 and not f.grasp[key]):
            return False
        if f.grasp[key] or f.touch[key]:
            self._last_hold[key] = self._t
            return True
        return self._t - self._last_hold.get(key, -100) <= 5

    def obj_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        ob = self.env.objects[name]
        return self.env.data.xpos[ob.body].copy(), self.env.data.xmat[ob.body].reshape(3, 3).copy()

    def base_pos(self, side: str) -> np.ndarray:
        return self.env.data.xpos[self.env.arms[side].base_body].copy()

    def pick_rot(self, side: str, obj: str, period: float, pitch: float = PICK_PITCH) -> np.ndarray:
        """Gripper rotation for a top grasp: pitched down, heading along a face of `obj` nearest
        the direction from the arm's base to the object."""
        pos, mat = self.obj_pose(obj)
        d = pos - self.base_pos(side)
        heading = float(np.arctan2(d[1], d[0]))
        psi = nearest_angle(yaw_of(mat), period, heading)
        # A heading far from the arm's own direction is hard to reach with a pitched wrist; a
        # near-vertical gripper turns about the vertical with the wrist alone.
        off = abs(float(np.angle(np.exp(1j * (psi - heading)))))
        steep = float(np.clip((off - 0.2) / 0.3, 0.0, 1.0))
        pitch = pitch + steep * max(0.0, STEEP_PITCH - pitch)
        return rot_z(psi) @ rot_y(pitch)

    def pick(self, side: str, obj: str, period: float, grasp_dz: float, hover: float = 0.08,
             pitch: float = PICK_PITCH) -> ArmPlan:
        """Reach above `obj`, descend, close; opens and backs off after a miss."""
        c = self.ctl[side]
        f = self.facts()
        pos, _ = self.obj_pose(obj)
        rot = self.pick_rot(side, obj, period, pitch)
        if self.closing[side] == 0 and not self._approaching[side]:  # a new approach begins
            self._approaching[side] = True
            err = self.approach_error(side) if self.approach_error is not None else None
            self.approach_offset[side] = np.zeros(2) if err is None else np.asarray(err, dtype=np.float64)
        elif self.closing[side] != 0:
            self._approaching[side] = False
        off = self.approach_offset[side]
        grasp_pt = pos + np.array([off[0], off[1], grasp_dz])
        hover_pt = grasp_pt + np.array([0.0, 0.0, hover])
        tcp, _ = c.measured()
        horiz = float(np.linalg.norm((tcp - grasp_pt)[:2]))
        if self.closing[side] > 0:
            self.closing[side] += 1
            if f.grasp[(side, obj)] and self.closing[side] > 10:
                return ArmPlan(grasp_pt + np.array([0, 0, 0.12]), rot, CLOSED, speed=0.25)
            shut = normalize_gripper(self.env.data.qpos[c.arm.finger_qpos[0]]) < 0.12
            if self.closing[side] > 45 or (shut and self.closing[side] > 10):  # closed on nothing: a miss
                self.closing[side] = -15  # open and back off for a while
            return ArmPlan(grasp_pt, rot, CLOSED, speed=0.05)
        if self.closing[side] < 0:
            self.closing[side] += 1
            return ArmPlan(hover_pt, rot, OPEN, speed=0.3)
        g = self.env.data.qpos[c.arm.finger_qpos[0]]
        opened = normalize_gripper(g) > 0.85
        if horiz > 0.012 or not opened:
            # go over the object first (never sweep through it)
            above = hover_pt if tcp[2] > grasp_pt[2] + 0.04 or horiz < 0.03 else tcp + np.array([0, 0, 0.05])
            return ArmPlan(above if horiz > 0.012 else hover_pt, rot, OPEN, speed=0.4)
        if tcp[2] > grasp_pt[2] + 0.006:
            return ArmPlan(grasp_pt, rot, OPEN, speed=0.25)
        self.closing[side] = 1
        return ArmPlan(grasp_pt, rot, CLOSED, speed=0.05)

    def act(self) -> np.ndarray:
        self._t += 1
        plans = self.plan()
        a = np.concatenate([self.ctl[side].step(plans[side], self.speed_scale) for side in ARM_SIDES]
                           ).astype(np.float32)
        lo, hi = self.env.action_space.low, self.env.action_space.high
        return np.clip(a, lo, hi)  # IK already clamps to joint limits; keep float32 rounding inside

    @abc.abstractmethod
    def plan(self) -> dict[str, ArmPlan]:
        """Each arm's next end-effector target and gripper command, from the current scene."""
