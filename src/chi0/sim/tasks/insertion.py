"""insertion / insertion_mirrored: one arm grasps the peg, the other the socket; the peg goes in.

Stages: 0 grasp (both arms reach and grasp), 1 lift-and-align (both lifted, peg brought in line
with the socket), 2 insert (peg pushed along the socket axis onto the pin).
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from chi0.sim.env import AlohaSimEnv
from chi0.sim.expert import CLOSED, LOW_PITCH, ArmPlan, Expert, nearest_angle, rot_z, yaw_of
from chi0.sim.failures import open_gripper, place, ring, run_expert_until
from chi0.sim.family import RIGID_MIRROR, TaskFamily, objects_off_table, rigid_state_names
from chi0.sim.model import ArmIndex, ObjectIndex
from chi0.sim.scoring import Facts, Rubric, SceneReader
from chi0.sim.spec import TaskSpec, task_pair

PEG_HALF = np.array([0.06, 0.01, 0.01])
SOCKET_REST_Z = 0.022  # the socket's bottom plate is 0.022 below its body origin
PEG_REST_Z = 0.01
ALIGN_MAX_ANGLE = np.deg2rad(10.0)
ALIGN_MAX_LATERAL = 0.008
ALIGN_MAX_GAP = 0.03
SOCKET_HALF_LEN = 0.06
INSERT_MEET = np.array([0.0, 0.5, 0.16])  # where both arms bring their objects

MILESTONES = {"grasp_peg": 15, "grasp_socket": 15, "lift": 20, "align": 20, "insert": 30}
# Regions in the ORIGINAL (unmirrored) frame: (x_lo, x_hi, y_lo, y_hi).
REGIONS = {"peg": {"default": (0.1, 0.2, 0.4, 0.6), "wide": (0.07, 0.23, 0.37, 0.63),
                   "ood": (0.05, 0.25, 0.34, 0.66)},
           "socket": {"default": (-0.2, -0.1, 0.4, 0.6), "wide": (-0.23, -0.07, 0.37, 0.63),
                      "ood": (-0.25, -0.05, 0.34, 0.66)}}

SPECS = task_pair(
    "insertion", roles={"peg": "right", "socket": "left"}, milestones=MILESTONES,
    prompts=("Grasp the peg with the right arm and the socket with the left arm, then insert the peg.",
             "Grasp the peg with the left arm and the socket with the right arm, then insert the peg."),
    objects=("peg", "socket"), num_stages=3, max_steps=500, nominal_stage_steps=(80, 60, 50), regions=REGIONS,
    rest_z={"peg": PEG_REST_Z, "socket": SOCKET_REST_Z})


# ----------------------------------------------------------------------------- scene facts and rubric
def peg_alignment(data: mujoco.MjData, objects: dict[str, ObjectIndex]) -> tuple[float, float, float, bool]:
    """(angle, lateral offset, gap of the peg tip to the socket entrance, aligned?).

    The gap is measured along the socket axis from the entrance facing the peg; negative
    means the tip is inside the socket.
    """
    peg, sock = objects["peg"], objects["socket"]
    p_pos, s_pos = data.xpos[peg.body], data.xpos[sock.body]
    p_ax = data.xmat[peg.body].reshape(3, 3)[:, 0]
    s_ax = data.xmat[sock.body].reshape(3, 3)[:, 0]
    toward = np.sign(np.dot(p_pos - s_pos, s_ax)) or 1.0
    s_dir = s_ax * toward  # from the socket centre toward the peg
    cosang = abs(float(np.dot(p_ax, s_ax)))
    angle = float(np.arccos(min(1.0, cosang)))
    rel = p_pos - s_pos
    lateral = float(np.linalg.norm(rel - np.dot(rel, s_dir) * s_dir))
    tip_axial = float(np.dot(rel, s_dir)) - PEG_HALF[0]  # tip of the peg nearest the socket
    gap = tip_axial - SOCKET_HALF_LEN
    aligned = angle < ALIGN_MAX_ANGLE and lateral < ALIGN_MAX_LATERAL and gap < ALIGN_MAX_GAP
    return angle, lateral, gap, aligned


class InsertionReader(SceneReader):
    """Adds the peg's contact with the socket's pin (`Facts.pin`) and the alignment (`Facts.aligned`)."""

    def __init__(self, model: mujoco.MjModel, spec: TaskSpec, arms: dict[str, ArmIndex],
                 objects: dict[str, ObjectIndex]) -> None:
        super().__init__(model, spec, arms, objects)
        self.labels[model.geom("pin").id] = 50
        self.peg_label = 10 + self.obj_names.index("peg")

    def finish(self, data: mujoco.MjData, facts: Facts) -> None:
        facts.aligned = self._aligned(data, facts)

    def _aligned(self, data: mujoco.MjData, facts: Facts) -> bool:
        if not (facts.lifted["peg"] and facts.lifted["socket"]):
            return False
        return peg_alignment(data, self.objects)[3]


def conditions(spec: TaskSpec, f: Facts) -> dict[str, bool]:
    """Which milestones hold in this instant (the tracker makes them sticky and cumulative)."""
    pa, sa = spec.roles["peg"], spec.roles["socket"]
    both_off = not f.on_table["peg"] and not f.on_table["socket"]
    return {
        "grasp_peg": f.grasp[(pa, "peg")],
        "grasp_socket": f.grasp[(sa, "socket")],
        "lift": f.held(pa, "peg") and f.held(sa, "socket"),
        "align": f.aligned,
        "insert": f.pin and both_off,
    }


def stage(spec: TaskSpec, f: Facts) -> int:
    pa, sa = spec.roles["peg"], spec.roles["socket"]
    if f.pin:
        return 2
    if f.held(pa, "peg") and f.held(sa, "socket"):
        return 2 if f.aligned else 1
    return 0


RUBRIC = Rubric(conditions, stage, goal="insert")


# ----------------------------------------------------------------------------- env
class InsertionEnv(AlohaSimEnv):
    """gym-aloha's insertion scene (a peg and a socket with a pin inside)."""

    scene = "insertion"
    reader_class = InsertionReader


# ----------------------------------------------------------------------------- expert
class InsertionExpert(Expert):
    """Each arm picks its object (peg / socket) from above; both lift to the meeting height; the
    socket is held level along x; the peg is brought onto the socket axis and pushed in."""

    def reset(self) -> None:
        super().reset()
        self._inserting = False
        self._jam = 0
        self._best_gap = 1.0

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


# ----------------------------------------------------------------------------- failure states
def _obj_dropped(obj: str) -> Callable:
    def apply(env, rng) -> None:
        side = env.spec_task.roles[obj]
        run_expert_until(env, lambda ex: ex.phase in ("align", "insert", "realign"))
        open_gripper(env, side)
        s = env.spec_task.x_sign * (1 if obj == "peg" else -1)
        xy = env.data.xpos[env.objects[obj].body][:2] + ring(rng, 0.02, 0.05)
        xy[0] = s * np.clip(s * xy[0], 0.05, 0.22)
        xy[1] = np.clip(xy[1], 0.38, 0.62)
        place(env, obj, xy, rng.uniform(-0.5, 0.5))
    return apply


def _peg_rotated(env, rng) -> None:
    xy = env.data.xpos[env.objects["peg"].body][:2].copy()
    place(env, "peg", xy, rng.choice([-1, 1]) * rng.uniform(np.deg2rad(25), np.deg2rad(45)))


def _socket_pushed_away(env, rng) -> None:
    s = -env.spec_task.x_sign
    if rng.random() < 0.5:
        xy = np.array([s * rng.uniform(0.21, 0.25), rng.uniform(0.4, 0.6)])
    else:
        xy = np.array([s * rng.uniform(0.1, 0.2), 0.5 + rng.choice([-1, 1]) * rng.uniform(0.11, 0.14)])
    place(env, "socket", xy, rng.uniform(-0.3, 0.3))


def _misaligned_grasp(env, rng) -> None:
    pa = env.spec_task.roles["peg"]
    run_expert_until(env, lambda ex: ex.closing[pa] >= 1)
    ob = env.objects["peg"]
    axis = env.data.xmat[ob.body].reshape(3, 3)[:, 0]
    env.data.qpos[ob.qpos:ob.qpos + 2] += axis[:2] * rng.choice([-1, 1]) * rng.uniform(0.02, 0.035)
    env.data.qvel[ob.dof:ob.dof + 6] = 0.0


FAILURE_STATES = {"peg_dropped": _obj_dropped("peg"), "socket_dropped": _obj_dropped("socket"),
                  "peg_rotated": _peg_rotated, "socket_pushed_away": _socket_pushed_away,
                  "misaligned_grasp": _misaligned_grasp}

FAMILY = TaskFamily(
    name="insertion", specs=SPECS, env_class=InsertionEnv, expert=InsertionExpert,
    failure_states=FAILURE_STATES, state_names=rigid_state_names(SPECS[0].objects), mirror=RIGID_MIRROR,
    stages=("grasp", "lift and align", "insert"), rubric=RUBRIC,
    hopeless=objects_off_table)
