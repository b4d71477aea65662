"""transfer_cube / transfer_cube_mirrored: the picker lifts the cube and hands it over to the receiver.

Stages: 0 pick (reach, grasp, lift), 1 hand over (meet, receiver grasps, picker releases).
The arms swap roles in the mirrored task (the left arm picks).
"""

from __future__ import annotations

import numpy as np

from chi0.sim.env import AlohaSimEnv
from chi0.sim.expert import CLOSED, OPEN, PICK_PITCH, ArmPlan, Expert, rot_x, rot_y, rot_z
from chi0.sim.failures import far_xy, open_gripper, place, ring, run_expert_until
from chi0.sim.family import RIGID_MIRROR, TaskFamily, objects_off_table, rigid_state_names
from chi0.sim.scoring import Facts, Rubric
from chi0.sim.spec import TaskSpec, task_pair

CUBE_HALF = 0.02
CUBE_REST_Z = 0.02
MEET = np.array([0.0, 0.5, 0.25])  # where the picker brings the cube for the hand-over

MILESTONES = {"grasp": 20, "lift": 20, "handover": 30, "release": 30}
# Regions in the ORIGINAL (unmirrored) frame: (x_lo, x_hi, y_lo, y_hi).
REGIONS = {"box": {"default": (0.0, 0.2, 0.4, 0.6), "wide": (-0.04, 0.24, 0.36, 0.64),
                   "ood": (-0.07, 0.27, 0.33, 0.67)}}

SPECS = task_pair(
    "transfer_cube", roles={"picker": "right", "receiver": "left"}, milestones=MILESTONES,
    prompts=("Pick up the cube with the right arm and hand it over to the left arm.",
             "Pick up the cube with the left arm and hand it over to the right arm."),
    objects=("box",), num_stages=2, max_steps=400, nominal_stage_steps=(60, 90), regions=REGIONS,
    rest_z={"box": CUBE_REST_Z})


# ----------------------------------------------------------------------------- rubric
def conditions(spec: TaskSpec, f: Facts) -> dict[str, bool]:
    """Which milestones hold in this instant (the tracker makes them sticky and cumulative)."""
    p, r = spec.roles["picker"], spec.roles["receiver"]
    receiver_holds = f.grasp[(r, "box")] and not f.on_table["box"]
    return {
        "grasp": f.grasp[(p, "box")],
        "lift": f.held(p, "box"),
        "handover": receiver_holds and f.touch[(p, "box")],
        "release": receiver_holds and not f.touch[(p, "box")] and f.lifted["box"],
    }


def stage(spec: TaskSpec, f: Facts) -> int:
    """Semantic stage from the scene: 1 once the cube is in the air with the picker or the receiver."""
    p, r = spec.roles["picker"], spec.roles["receiver"]
    in_air = f.lifted["box"]
    return 1 if in_air and (f.grasp[(p, "box")] or f.touch[(r, "box")] or f.grasp[(r, "box")]) else 0


RUBRIC = Rubric(conditions, stage, goal="release", prerequisites={"release": "handover"})


# ----------------------------------------------------------------------------- env
class TransferCubeEnv(AlohaSimEnv):
    """gym-aloha's transfer-cube scene (one red cube)."""

    scene = "transfer_cube"


# ----------------------------------------------------------------------------- expert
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
        """The picker's hand-over pose: heading toward the receiver, pitched down (the original task's;
        the mirrored task's is its mirror image)."""
        return self.task_rot(rot_z(np.pi) @ rot_y(PICK_PITCH))

    def receiver_rot(self) -> np.ndarray:
        """The receiver's: heading toward the picker, fingers closing vertically (the mirrored task's is its
        mirror image; until issue 25 §5 it was this pose turned half a turn about the vertical, which
        reaches the same grasp with the wrist rotated the other way: +1.6 rad where the mirror of the
        original demonstrations turns it to −1.6)."""
        return self.task_rot(rot_z(0.0) @ rot_x(np.pi / 2))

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


# ----------------------------------------------------------------------------- failure states
def _cube_dropped(env, rng) -> None:
    p = env.spec_task.roles["picker"]
    run_expert_until(env, lambda ex: ex.holding(p, "box") and env.data.xpos[env.objects["box"].body][2] > 0.09)
    open_gripper(env, p)
    xy = env.data.xpos[env.objects["box"].body][:2] + ring(rng, 0.03, 0.07)
    xy[0] = np.clip(xy[0] * env.spec_task.x_sign, -0.02, 0.24) * env.spec_task.x_sign
    place(env, "box", xy, rng.uniform(-np.pi / 4, np.pi / 4))


def missed_grasp(env, rng) -> None:
    p = env.spec_task.roles["picker"]
    run_expert_until(env, lambda ex: ex.closing[p] >= 1)
    xy = env.data.xpos[env.objects["box"].body][:2] + ring(rng, 0.045, 0.06)
    place(env, "box", xy, 0.0)


def cube_rotated(env, rng) -> None:
    xy = env.data.xpos[env.objects["box"].body][:2].copy()
    place(env, "box", xy, rng.choice([-1, 1]) * rng.uniform(np.deg2rad(20), np.deg2rad(44)))


def _handover_dropped(env, rng) -> None:
    p = env.spec_task.roles["picker"]
    run_expert_until(env, lambda ex: ex.phase == "receive")
    open_gripper(env, p)
    s = env.spec_task.x_sign
    xy = np.array([s * rng.uniform(0.0, 0.08), 0.5 + rng.uniform(-0.06, 0.06)])
    place(env, "box", xy, rng.uniform(-np.pi / 4, np.pi / 4))


def _cube_pushed_away(env, rng) -> None:
    place(env, "box", far_xy(rng, env.spec_task.x_sign, (0.21, 0.26)), rng.uniform(-0.3, 0.3))


FAILURE_STATES = {"cube_dropped": _cube_dropped, "missed_grasp": missed_grasp, "cube_rotated": cube_rotated,
                  "handover_dropped": _handover_dropped, "cube_pushed_away": _cube_pushed_away}

FAMILY = TaskFamily(
    name="transfer_cube", specs=SPECS, env_class=TransferCubeEnv, expert=TransferCubeExpert,
    failure_states=FAILURE_STATES, state_names=rigid_state_names(SPECS[0].objects), mirror=RIGID_MIRROR,
    stages=("pick", "hand over"), rubric=RUBRIC,
    hopeless=objects_off_table)
