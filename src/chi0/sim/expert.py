"""Closed-loop scripted experts that act from ANY state.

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

from chi0.sim.env import ARM_SIDES, AlohaSimEnv
from chi0.sim.ik import ArmIK, rot_error
from chi0.sim.model import CONTROL_HZ, ArmIndex, normalize_gripper, tcp_pose
from chi0.sim.scoring import Facts, peg_alignment
from chi0.sim.tasks import BIN_HALF, PEG_HALF

DT = 1.0 / CONTROL_HZ
OPEN, CLOSED = 1.0, 0.0
PICK_PITCH = np.deg2rad(60.0)
LOW_PITCH = np.deg2rad(80.0)  # near-vertical for the flat peg and socket
STEEP_PITCH = np.deg2rad(85.0)  # for objects rotated away from the arm's heading
MEET = np.array([0.0, 0.5, 0.25])
INSERT_MEET = np.array([0.0, 0.5, 0.16])
BIN_CARRY_Z = 0.14  # the cube's height when carried over the bin
BIN_DROP_Z = 0.075  # and when the receiver lets go (its bottom just above the walls)
BIN_LOWER_SPEED = 0.04  # m/s: lowered in gently
# where the 1st, 2nd, 3rd cube go in the bin: (toward the picker, along y) from its centre, 7.5 cm apart
BIN_DROP_SPOTS = ((0.0, -0.075), (0.0, 0.075), (0.0, 0.0))
BIN_CARRY_SPEED = 0.15  # m/s: a cube held by its sides swings if carried faster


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
        self._inserting = False
        self._jam = 0
        self._best_gap = 1.0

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


class TransferCubeExpert(Expert):
    """Picker grasps the cube from above, brings it to the meeting point; the receiver grasps it
    (fingers closing vertically) and the picker lets go."""

    def current_object(self) -> str:
        """The cube this hand-over is about."""
        return "box"

    # transfer_cube's stage 1 (hand over) starts with the first hold in the air
    handover_stage = 1

    def stage_offset(self) -> int:
        return 0

    def receiver_holds(self, obj: str) -> bool:
        return self.facts().grasp[(self.spec.roles["receiver"], obj)]

    def after_handover(self, obj: str) -> dict[str, ArmPlan]:
        """The receiver holds the cube alone: the picker backs off, the receiver keeps it."""
        p, r = self.spec.roles["picker"], self.spec.roles["receiver"]
        s = self.spec.x_sign
        self._set_stage(1)
        self.phase = "retreat"
        return {p: ArmPlan(MEET + np.array([s * 0.15, 0.0, 0.05]), self.picker_rot(), OPEN),
                r: ArmPlan(self.ctl[r].ref_pos.copy(), self.receiver_rot(), CLOSED)}

    def picker_rot(self) -> np.ndarray:
        """The picker's hand-over pose: heading toward the receiver, pitched down."""
        return rot_z(np.pi if self.spec.x_sign > 0 else 0.0) @ rot_y(PICK_PITCH)

    def receiver_rot(self) -> np.ndarray:
        """The receiver's: heading toward the picker, fingers closing vertically."""
        return rot_z(0.0 if self.spec.x_sign > 0 else np.pi) @ rot_x(np.pi / 2)

    def _set_stage(self, st: int) -> None:
        super()._set_stage(self.stage_offset() + st)

    def plan(self) -> dict[str, ArmPlan]:
        f = self.facts()
        p, r = self.spec.roles["picker"], self.spec.roles["receiver"]
        s = self.spec.x_sign  # +1: picker on the right (x > 0)
        box = self.current_object()
        cube, _ = self.obj_pose(box)
        meet = MEET.copy()
        p_rot, r_rot = self.picker_rot(), self.receiver_rot()
        r_wait = meet + np.array([-s * 0.12, 0.0, -0.02])
        r_grasp_off = np.array([-s * 0.008, 0.0, 0.0])

        in_air = f.lifted[box]
        # a closed gripper that still touches the lifted cube holds it (one pad may lose contact briefly)
        picker_holds = self.holding(p, box)
        receiver_holds = self.receiver_holds(box)

        if receiver_holds and in_air and not f.touch[(p, box)]:
            return self.after_handover(box)
        if receiver_holds and in_air:
            self._set_stage(self.handover_stage)
            self.phase = "release"
            self.closing[r] += 1
            let_go = self.closing[r] > 10
            hold_p = self.ctl[p].ref_pos.copy()
            hold_r = self.ctl[r].ref_pos.copy()
            return {p: ArmPlan(hold_p, p_rot, OPEN if let_go else CLOSED, speed=0.05),
                    r: ArmPlan(hold_r, r_rot, CLOSED, speed=0.05)}
        if picker_holds and in_air:
            self._set_stage(self.handover_stage)
            # bring the cube to the meeting point, then the receiver comes in
            target_p = meet + np.array([s * 0.0, 0.0, 0.0])
            cp = self.ctl[p]
            tcp_p, _ = cp.measured()
            # the cube may sit anywhere between the fingers: steer by the cube, not the TCP
            off = cube - tcp_p
            p_goal = target_p - off
            at_meet = np.linalg.norm(cube - target_p) < 0.015
            if not at_meet:
                self.phase = "to_meet"
                self.closing[r] = 0
                return {p: ArmPlan(p_goal, p_rot, CLOSED, speed=0.3), r: ArmPlan(r_wait, r_rot, OPEN)}
            self.phase = "receive"
            r_goal = cube + r_grasp_off
            cr = self.ctl[r]
            tcp_r, _ = cr.measured()
            near = np.linalg.norm(tcp_r - r_goal) < 0.008
            if self.closing[r] > 0 or near:
                self.closing[r] += 1
                return {p: ArmPlan(p_goal, p_rot, CLOSED, speed=0.1), r: ArmPlan(r_goal, r_rot, CLOSED, 0.05)}
            # approach along x at the cube's height
            lateral = np.linalg.norm((tcp_r - r_goal)[1:])
            way = r_goal if lateral < 0.01 else r_goal + np.array([-s * 0.08, 0.0, 0.0])
            return {p: ArmPlan(p_goal, p_rot, CLOSED, speed=0.1), r: ArmPlan(way, r_rot, OPEN, speed=0.25)}
        # cube not under control: (re-)pick it; the receiver opens and waits
        self._set_stage(0)
        self.phase = "pick"
        self.closing[r] = 0
        r_plan = ArmPlan(r_wait, r_rot, OPEN)
        if receiver_holds or f.touch[(r, box)]:
            r_plan = ArmPlan(self.ctl[r].ref_pos + np.array([-s * 0.05, 0, 0.03]), r_rot, OPEN)
        return {p: self.pick(p, box, np.pi / 2, grasp_dz=0.012), r: r_plan}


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
        level = rot_z(0.0 if s > 0 else np.pi)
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


class InsertionExpert(Expert):
    """Each arm picks its object (peg / socket) from above; both lift to the meeting height; the
    socket is held level along x; the peg is brought onto the socket axis and pushed in."""

    def __init__(self, env: AlohaSimEnv) -> None:
        super().__init__(env)

    def plan(self) -> dict[str, ArmPlan]:
        f = self.facts()
        pa, sa = self.spec.roles["peg"], self.spec.roles["socket"]
        s = self.spec.x_sign
        plans: dict[str, ArmPlan] = {}
        peg_held = self.holding(pa, "peg")
        sock_held = self.holding(sa, "socket")
        sock_center = INSERT_MEET + np.array([-s * 0.07, 0.0, 0.0])
        # desired socket pose: axis along x (yaw 0 or pi, whichever is nearer)
        if sock_held:
            plans[sa] = self._carry(sa, "socket", sock_center, ref_yaw=0.0, period=np.pi)
        else:
            plans[sa] = self.pick(sa, "socket", np.pi, grasp_dz=0.012, pitch=LOW_PITCH)
        if not (peg_held and sock_held):
            self._inserting = False
        if not peg_held:
            plans[pa] = self.pick(pa, "peg", np.pi, grasp_dz=0.022, pitch=LOW_PITCH)
            self._set_stage(0)
            self.phase = "grasp"
            return plans
        if not sock_held or not f.lifted["socket"]:
            # hold the peg up and wait for the socket
            hold = INSERT_MEET + np.array([s * 0.2, 0.0, 0.0])
            plans[pa] = self._carry(pa, "peg", hold, ref_yaw=0.0, period=np.pi)
            self._set_stage(0)
            self.phase = "wait_socket"
            return plans
        # both held: align the peg with the measured socket axis, then insert
        spos, smat = self.obj_pose("socket")
        s_ax = smat[:, 0] * (np.sign(np.dot(smat[:, 0], [s, 0, 0])) or 1.0)  # toward the peg side
        angle, _, gap, aligned = peg_alignment(self.env.data, self.env.objects)
        ppos, pmat = self.obj_pose("peg")
        p_ax = pmat[:, 0] * (np.sign(np.dot(pmat[:, 0], -s_ax)) or 1.0)  # toward the socket
        tip_rel = ppos + p_ax * PEG_HALF[0] - spos
        tip_lat = float(np.linalg.norm(tip_rel - np.dot(tip_rel, s_ax) * s_ax))
        pre = spos + s_ax * (0.06 + PEG_HALF[0] + 0.02)
        inserted = spos + s_ax * (0.06 + PEG_HALF[0] - 0.03)
        sock_settled = np.linalg.norm(spos - sock_center) < 0.02
        if self.phase == "insert":
            # a jam: the tip stops advancing at the entrance -> back off and re-align
            self._jam = self._jam + 1 if gap > self._best_gap - 1e-3 else 0
            self._best_gap = min(self._best_gap, gap)
        keep = self.phase == "insert" and tip_lat < 0.007 and angle < np.deg2rad(8) and self._jam < 20
        start = (aligned and gap < 0.025 and tip_lat < 0.004 and angle < np.deg2rad(4) and sock_settled
                 and self.phase != "insert")
        if keep or start:
            goal = inserted
            if start:
                self._best_gap, self._jam = gap, 0
            self.phase = "insert"
            self._inserting = True
        else:
            # re-align just outside the entrance: pulling a jammed peg far back makes it slip
            goal = pre if not self._inserting else spos + s_ax * (0.06 + PEG_HALF[0] + 0.008)
            self.phase = "realign" if self._inserting else "align"
        # Stage 2 (insert) starts when the peg first enters the approach; backing off to re-align
        # at the entrance is part of inserting, not a return to stage 1.
        self._set_stage(2 if self._inserting else 1)
        axis_yaw = yaw_of(np.column_stack([-s_ax, np.cross([0, 0, 1], -s_ax), [0, 0, 1]]))
        plans[pa] = self._carry(pa, "peg", goal, ref_yaw=axis_yaw, period=np.pi,
                                speed={"insert": 0.05, "realign": 0.04}.get(self.phase, 0.18))
        return plans

    def _carry(self, side: str, obj: str, goal: np.ndarray, ref_yaw: float, period: float,
               speed: float = 0.25) -> ArmPlan:
        """Move the held object's centre to `goal` with its long axis at yaw `ref_yaw` (mod period),
        level; the gripper pose follows from the measured object-in-gripper transform."""
        c = self.ctl[side]
        tcp, grot = c.measured()
        opos, omat = self.obj_pose(obj)
        # desired object rotation: yaw about z only, level
        cur_yaw = yaw_of(omat)
        want_yaw = nearest_angle(ref_yaw, period, cur_yaw)
        o_des = rot_z(want_yaw)
        # object frame from its measured pose, with roll/pitch kept small by construction
        rel_rot = omat.T @ grot  # gripper in object frame
        rel_pos = omat.T @ (tcp - opos)
        g_rot = o_des @ rel_rot
        g_pos = goal + o_des @ rel_pos
        # keep the reference pointing as the measured grasp asks (closed loop on the object)
        return ArmPlan(g_pos, g_rot, CLOSED, speed=speed, ang_speed=0.6)


def make_expert(env: AlohaSimEnv) -> Expert:
    """The scripted expert for `env`'s task (acts from whatever state the env is in)."""
    inner = getattr(env, "unwrapped", env)
    if not isinstance(inner, AlohaSimEnv):
        raise TypeError(f"make_expert: expected a chi0.sim env, got {type(inner).__name__}")
    if inner.spec_task.base == "transfer_cube":
        return TransferCubeExpert(inner)
    if inner.spec_task.base == "handover_bin":
        return HandoverBinExpert(inner)
    if inner.spec_task.base == "towel_fold":
        from chi0.sim.towel_expert import TowelFoldExpert  # cycle broken on purpose: it subclasses Expert

        return TowelFoldExpert(inner)
    return InsertionExpert(inner)
