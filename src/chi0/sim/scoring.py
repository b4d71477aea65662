"""What the scene says after each control step: contacts, grasps, lifts, alignment; and the
milestone / stage / retry bookkeeping built on it.

Everything is computed from MuJoCo state (contacts and poses), never from what a policy
intended, so the same rules score an expert, a learned policy or a replayed episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from chi0.sim.model import ArmIndex, ObjectIndex, tcp_pose
from chi0.sim.stages import LiveStages
from chi0.sim.tasks import BIN_FLOOR_T, BIN_HALF, BIN_WALL_T, LIFT_MARGIN, PEG_HALF, REST_Z, TaskSpec

_REST = REST_Z
ALIGN_MAX_ANGLE = np.deg2rad(10.0)
ALIGN_MAX_LATERAL = 0.008
ALIGN_MAX_GAP = 0.03
SOCKET_HALF_LEN = 0.06


@dataclass
class Facts:
    touch: dict[tuple[str, str], bool]  # (side, object) -> any finger touches
    grasp: dict[tuple[str, str], bool]  # (side, object) -> both fingers touch
    on_table: dict[str, bool]
    lifted: dict[str, bool]
    pin: bool = False  # peg touches the socket's pin
    aligned: bool = False  # peg in line with the socket, close to its entrance
    in_bin: dict[str, bool] = field(default_factory=dict)  # handover_bin: cube rests inside the bin, untouched

    def binned(self) -> int:
        return sum(self.in_bin.values())

    def held(self, side: str, obj: str) -> bool:
        return self.grasp[(side, obj)] and self.lifted[obj]


class SceneReader:
    """Turns MjData into `Facts` for one task."""

    def __init__(self, model: mujoco.MjModel, spec: TaskSpec, arms: dict[str, ArmIndex],
                 objects: dict[str, ObjectIndex]) -> None:
        self.spec = spec
        self.arms = arms
        self.objects = objects
        # geom label: 0 none, 1 table, 10+k object k, 100+2*side+finger fingers, 50 pin
        self.labels = np.zeros(model.ngeom, dtype=np.int64)
        self.labels[model.geom("table").id] = 1
        self.obj_names = list(objects)
        for k, name in enumerate(self.obj_names):
            self.labels[objects[name].geoms] = 10 + k
        self.side_names = list(arms)
        for s, side in enumerate(self.side_names):
            for f, g in enumerate(arms[side].finger_geoms):
                self.labels[g] = 100 + 2 * s + f
        self.peg_label = -1
        self.bin_body = model.body("bin").id if spec.base == "handover_bin" else -1
        if "socket" in objects:
            self.labels[model.geom("pin").id] = 50
            self.peg_label = 10 + self.obj_names.index("peg")

    def read(self, data: mujoco.MjData) -> Facts:
        n = data.ncon
        touch = {(s, o): False for s in self.side_names for o in self.obj_names}
        fingers = {(s, o): set() for s in self.side_names for o in self.obj_names}
        on_table = {o: False for o in self.obj_names}
        pin = False
        if n:
            pairs = self.labels[data.contact.geom[:n]]
            for a, b in pairs:
                if a > b:
                    a, b = b, a
                if a == 1 and 10 <= b < 50:
                    on_table[self.obj_names[b - 10]] = True
                elif 10 <= a < 50 and b >= 100:
                    s, f = divmod(b - 100, 2)
                    key = (self.side_names[s], self.obj_names[a - 10])
                    fingers[key].add(f)
                elif b == 50 and a == self.peg_label:
                    pin = True
        grasp = {k: len(v) == 2 for k, v in fingers.items()}
        touch = {k: len(v) > 0 for k, v in fingers.items()}
        lifted = {}
        for o in self.obj_names:
            z = data.xpos[self.objects[o].body][2]
            lifted[o] = (not on_table[o]) and z > _REST[o] + LIFT_MARGIN
        facts = Facts(touch=touch, grasp=grasp, on_table=on_table, lifted=lifted, pin=pin)
        if self.spec.base == "insertion":
            facts.aligned = self._aligned(data, facts)
        if self.spec.base == "handover_bin":
            centre = data.xpos[self.bin_body][:2]
            for o in self.obj_names:
                pos = data.xpos[self.objects[o].body]
                inside = bool(np.all(np.abs(pos[:2] - centre) < BIN_HALF + BIN_WALL_T) and pos[2] < BIN_FLOOR_T + 0.05)  # resting, or leaning on a wall
                facts.in_bin[o] = inside and not any(touch[(s, o)] for s in self.side_names)
        return facts

    def _aligned(self, data: mujoco.MjData, facts: Facts) -> bool:
        if not (facts.lifted["peg"] and facts.lifted["socket"]):
            return False
        return peg_alignment(data, self.objects)[3]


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


def milestone_conditions(spec: TaskSpec, f: Facts) -> dict[str, bool]:
    """Which milestones hold in this instant (the tracker makes them sticky and cumulative)."""
    if spec.base == "transfer_cube":
        p, r = spec.roles["picker"], spec.roles["receiver"]
        receiver_holds = f.grasp[(r, "box")] and not f.on_table["box"]
        return {
            "grasp": f.grasp[(p, "box")],
            "lift": f.held(p, "box"),
            "handover": receiver_holds and f.touch[(p, "box")],
            "release": receiver_holds and not f.touch[(p, "box")] and f.lifted["box"],
        }
    if spec.base == "handover_bin":
        return _bin_conditions(spec, f)
    pa, sa = spec.roles["peg"], spec.roles["socket"]
    both_off = not f.on_table["peg"] and not f.on_table["socket"]
    return {
        "grasp_peg": f.grasp[(pa, "peg")],
        "grasp_socket": f.grasp[(sa, "socket")],
        "lift": f.held(pa, "peg") and f.held(sa, "socket"),
        "align": f.aligned,
        "insert": f.pin and both_off,
    }


def _bin_conditions(spec: TaskSpec, f: Facts) -> dict[str, bool]:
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


def bin_stage(spec: TaskSpec, f: Facts) -> int:
    """handover_bin: 2n while the next cube is picked and handed over, 2n+1 while the receiver
    alone carries it to the bin (n cubes already binned); the last stage once all are in."""
    p, r = spec.roles["picker"], spec.roles["receiver"]
    n = f.binned()
    carrying = any(f.grasp[(r, o)] and f.lifted[o] and not f.touch[(p, o)] for o in spec.objects if not f.in_bin[o])
    return min(2 * n + int(carrying), spec.num_stages - 1)


# Milestones that count only once another has actually been seen (not merely implied by the
# cumulative rubric): the receiver holding the cube is a hand-over only if the picker held it
# together with the receiver first. Without this, a receiver that grabs the cube by itself — an
# un-mirrored policy's right arm reaching the cube in the mirrored task does — scored a success.
PREREQUISITES: dict[str, dict[str, str]] = {"transfer_cube": {"release": "handover"},
                                            "handover_bin": {f"binned_{k}": f"handover_{k}" for k in (1, 2, 3)}}
GOAL = {"transfer_cube": "release", "insertion": "insert", "handover_bin": "binned_3"}


def success(spec: TaskSpec, f: Facts, observed: frozenset[str] | set[str] = frozenset()) -> bool:
    """The task's final milestone holds now, its prerequisites having been `observed` (or holding now)."""
    return gated_conditions(spec, f, observed)[GOAL[spec.base]]


def gated_conditions(spec: TaskSpec, f: Facts, observed: frozenset[str] | set[str]) -> dict[str, bool]:
    """`milestone_conditions` with every milestone whose prerequisite was never seen held false."""
    cond = milestone_conditions(spec, f)
    for name, needed in PREREQUISITES.get(spec.base, {}).items():
        if cond[name] and not (needed in observed or cond[needed]):
            cond[name] = False
    return cond


def stage_of(spec: TaskSpec, f: Facts) -> int:
    """Semantic stage from the scene (see chi0.sim.tasks for the stage list)."""
    if spec.base == "transfer_cube":
        p, r = spec.roles["picker"], spec.roles["receiver"]
        in_air = f.lifted["box"]
        return 1 if in_air and (f.grasp[(p, "box")] or f.touch[(r, "box")] or f.grasp[(r, "box")]) else 0
    if spec.base == "handover_bin":
        return bin_stage(spec, f)
    pa, sa = spec.roles["peg"], spec.roles["socket"]
    if f.pin:
        return 2
    if f.held(pa, "peg") and f.held(sa, "socket"):
        return 2 if f.aligned else 1
    return 0


@dataclass
class Tracker:
    """Sticky milestones, score, online stage progress and retry counts for one episode.

    `raw_stage` is the scene's stage at the last update, contact flicker and all; `stage` is
    that reading debounced live by `LiveStages` (the post-hoc label rules, applied causally).
    """

    spec: TaskSpec
    reached: list[str] = field(default_factory=list)
    stage: int = 0
    steps_in_stage: int = 0
    raw_stage: int = 0
    live: LiveStages = field(default_factory=LiveStages)
    attempts: dict[tuple[str, str], int] = field(default_factory=dict)
    observed: set[str] = field(default_factory=set)  # milestones whose condition actually held at some step
    succeeded: bool = False  # the goal held (with its prerequisites seen) at the last update
    airborne: set[str] = field(default_factory=set)  # objects lifted since they last rested on the table
    drops: list[str] = field(default_factory=list)  # objects that landed on the table at the last update
    _gripper_open: dict[str, bool] = field(default_factory=dict)

    @property
    def score(self) -> int:
        return int(sum(self.spec.milestones[m] for m in self.reached))

    @property
    def retries(self) -> int:
        return int(sum(max(0, n - 1) for n in self.attempts.values()))

    @property
    def stage_progress(self) -> float:
        """DESIGN.md's k/S + (1/S)·pos/len, with len the task's nominal stage length online."""
        s = self.spec.num_stages
        nominal = self.spec.nominal_stage_steps[self.stage]
        return self.stage / s + min(self.steps_in_stage / nominal, 0.99) / s

    def update(self, f: Facts) -> None:
        cond = gated_conditions(self.spec, f, self.observed)
        self.observed.update(n for n, held in cond.items() if held)
        self.succeeded = cond[GOAL[self.spec.base]]
        names = list(self.spec.milestones)
        for i, name in enumerate(names):
            if cond[name] and name not in self.reached:
                # Rubric milestones are cumulative: a later one implies the earlier sub-goals.
                for earlier in names[: i + 1]:
                    if earlier not in self.reached:
                        self.reached.append(earlier)
        self.reached.sort(key=names.index)
        self.drops = []
        for obj, up in f.lifted.items():
            if up:
                self.airborne.add(obj)
            elif obj in self.airborne and f.on_table[obj]:
                # A lifted object is back on the table: a drop (the only thing that explains a
                # return to an earlier stage in the post-hoc labels, chi0.sim.stages).
                self.airborne.discard(obj)
                self.drops.append(obj)
        self.raw_stage = stage_of(self.spec, f)
        self.stage = self.live.update(self.raw_stage, self.drops)
        self.steps_in_stage = self.live.steps_in_stage

    def note_gripper(self, data: mujoco.MjData, arms: dict[str, ArmIndex], objects: dict[str, ObjectIndex],
                     gripper_cmd: dict[str, float]) -> None:
        """Count a grasp attempt when a gripper command closes within 8 cm of an object."""
        for side, g in gripper_cmd.items():
            was_open = self._gripper_open.get(side, True)
            now_open = g > 0.5
            if was_open and not now_open:
                tcp, _ = tcp_pose(data, arms[side])
                dists = {o: float(np.linalg.norm(data.xpos[ob.body] - tcp)) for o, ob in objects.items()}
                obj = min(dists, key=dists.get)
                if dists[obj] < 0.08:
                    key = (side, obj)
                    self.attempts[key] = self.attempts.get(key, 0) + 1
            self._gripper_open[side] = now_open
