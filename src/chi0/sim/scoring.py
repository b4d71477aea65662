"""What the scene says after each control step: contacts, grasps, lifts, alignment; and the
milestone / stage / retry bookkeeping built on it.

Everything is computed from MuJoCo state (contacts and poses), never from what a policy
intended, so the same rules score an expert, a learned policy or a replayed episode.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from chi0.sim.model import ArmIndex, ObjectIndex, tcp_pose
from chi0.sim.spec import LIFT_MARGIN, TaskSpec
from chi0.sim.stages import LiveStages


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

    def carrying(self, side: str) -> bool:
        """This arm holds an object in the air (an operator may drop it)."""
        return any(self.grasp[(side, o)] and self.lifted[o] for o in self.lifted)


class SceneReader:
    """Turns MjData into `Facts` for one task of rigid objects. A family adds its own facts by
    overriding `finish` (and labels in `__init__`), e.g. insertion's alignment, handover_bin's bin."""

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
        self.peg_label = -1  # the object whose contact with the geom labelled 50 is `Facts.pin` (insertion)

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
            lifted[o] = (not on_table[o]) and z > self.spec.rest_z[o] + LIFT_MARGIN
        facts = Facts(touch=touch, grasp=grasp, on_table=on_table, lifted=lifted, pin=pin)
        self.finish(data, facts)
        return facts

    def finish(self, data: mujoco.MjData, facts: Facts) -> None:
        """A family's own facts, from the common ones (none here)."""


@dataclass(frozen=True)
class Rubric:
    """How a family scores a scene: which milestones hold in an instant, its semantic stage, the goal.

    `prerequisites` name milestones that count only once another has actually been seen (not merely
    implied by the cumulative rubric): the receiver holding the cube is a hand-over only if the picker
    held it together with the receiver first. Without this, a receiver that grabs the cube by itself —
    an un-mirrored policy's right arm reaching the cube in the mirrored task does — scored a success.
    """

    conditions: Callable[[TaskSpec, Any], dict[str, bool]]  # (spec, facts) -> milestone -> holds now
    stage: Callable[[TaskSpec, Any], int]  # (spec, facts) -> stage index (see the family's stage names)
    goal: str  # the milestone whose holding is success
    prerequisites: Mapping[str, str] = field(default_factory=dict)  # milestone -> milestone seen first

    def gated(self, spec: TaskSpec, f: Any, observed: frozenset[str] | set[str]) -> dict[str, bool]:
        """`conditions` with every milestone whose prerequisite was never seen held false."""
        cond = self.conditions(spec, f)
        for name, needed in self.prerequisites.items():
            if cond[name] and not (needed in observed or cond[needed]):
                cond[name] = False
        return cond

    def success(self, spec: TaskSpec, f: Any, observed: frozenset[str] | set[str] = frozenset()) -> bool:
        """The goal holds now, its prerequisites having been `observed` (or holding now)."""
        return self.gated(spec, f, observed)[self.goal]


@dataclass
class Tracker:
    """Sticky milestones, score, online stage progress and retry counts for one episode.

    `raw_stage` is the scene's stage at the last update, contact flicker and all; `stage` is
    that reading debounced live by `LiveStages` (the post-hoc label rules, applied causally).
    """

    spec: TaskSpec
    rubric: Rubric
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
        cond = self.rubric.gated(self.spec, f, self.observed)
        self.observed.update(n for n, held in cond.items() if held)
        self.succeeded = cond[self.rubric.goal]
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
        self.raw_stage = self.rubric.stage(self.spec, f)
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
