"""`towel_fold` / `towel_fold_mirrored` as a gymnasium env: the rigid tasks' AlohaSimEnv with the
towel scene (`cloth`), its scene facts, milestones, stages and initial states.

What differs from the rigid tasks, and why:
- `observation.environment_state` is the 15-float cloth descriptor (four corners and the centroid),
  not object poses: a compact, documented summary, as issue 18 asks, not all 81 vertices.
- The grasp is simplified (a pin, `cloth`); `info["grasp_pin"]` says so in every step.
- A pinned corner that comes loose above the table is a "drop" (`info["drops"]`): the one event that
  explains a return to an earlier stage in the post-hoc stage labels (chi0.sim.stages).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from chi0.sim.env import AlohaSimEnv
from chi0.sim.family import OFF_TABLE_DEPTH
from chi0.sim.model import ARM_SIDES, arm_index, tcp_pose
from chi0.sim.scoring import Tracker
from chi0.sim.spec import TABLE_Z
from chi0.sim.tasks.towel.cloth import (
    CLEAR_HEIGHT,
    CORNERS,
    PAIR_TOL,
    FoldGeometry,
    Towel,
    TowelConfig,
    build_model,
    folded,
    info_notes,
)

LIFTED_Z = 0.05  # a held corner this high is lifted
LAID_Z = 0.02  # and this low is laid down
FOLD_BEGUN = 0.8  # held corners closer than this × size to their partners: the fold has begun
SLIP_Z = 0.03
GRASP_NEAR_Z = 0.08  # a gripper closing with its TCP lower than this is a grasp attempt  # a pin lost with the corner this high is a slip, not a release
# (left-arm corner, right-arm corner) -> their partners across the fold, for each edge of the towel
# and either arm assignment: a towel turned by more than 90° (ood) puts far_right in the left hand
FOLD_EDGES = {("near_left", "near_right"): ("far_left", "far_right"),
          ("far_left", "far_right"): ("near_left", "near_right"),
          ("near_left", "far_left"): ("near_right", "far_right"),
          ("near_right", "far_right"): ("near_left", "far_left")}
EDGES = {**FOLD_EDGES, **{(b, a): (pb, pa) for (a, b), (pa, pb) in FOLD_EDGES.items()}}
# init distribution: (x range of the shift in the ORIGINAL frame, y half-range, yaw half-range)
TOWEL_INITS = {"default": ((0.0, 0.03), 0.02, 0.0), "wide": ((-0.03, 0.06), 0.05, np.deg2rad(15)),
               "ood": ((-0.02, 0.05), 0.03, np.pi)}
# ood: a corner or edge flipped over (beyond a random line 0-60 % of the half size from the centre),
# tilted, raised and dropped: it lands crumpled
OOD_FLAP = (0.0, 0.6)
OOD_TILT = (0.1, 0.4)  # rad
OOD_LIFT = 0.06
OOD_SETTLE_STEPS = 60


@dataclass
class TowelFacts:
    """What the towel scene says after a control step."""

    pins: dict[str, int | None]  # side -> pinned vertex
    corners: dict[str, np.ndarray]  # corner name -> xyz
    geometry: FoldGeometry
    tcp_z: dict[str, float]
    held_edge: tuple[str, str] | None = None  # (left corner, right corner) pinned, one per arm, adjacent
    slipped: list[str] = field(default_factory=list)  # corners that came loose in the air this step
    pin_z: dict[int, float] = field(default_factory=dict)  # height of each pinned vertex

    def height_of(self, vertex: int) -> float:
        return self.pin_z.get(vertex, 0.0)

    def carrying(self, side: str) -> bool:
        """This arm holds a towel vertex above the lifted height (an operator may drop it)."""
        v = self.pins[side]
        return v is not None and self.height_of(v) > LIFTED_Z

    def partner_dist(self) -> float:
        """Largest xy distance of a held corner to its partner (inf when no edge is held)."""
        if self.held_edge is None:
            return float("inf")
        return max(float(np.linalg.norm((self.corners[a] - self.corners[b])[:2]))
                   for a, b in zip(self.held_edge, EDGES[self.held_edge], strict=True))


class TowelReader:
    """MjData -> TowelFacts (the rigid tasks' SceneReader has the same `read`)."""

    def __init__(self, towel: Towel, arms: dict[str, Any]) -> None:
        self.towel, self.arms = towel, arms
        self.slipped: list[str] = []  # set by the env's pin update, consumed by the next read

    def read(self, data: mujoco.MjData) -> TowelFacts:
        t = self.towel
        pins = {s: t.pinned(data, s) for s in ARM_SIDES}
        v = data.flexvert_xpos
        corners = {c: v[t.corner_ids[c]].copy() for c in CORNERS}
        by_vertex = {t.corner_ids[c]: c for c in CORNERS}
        held = (by_vertex.get(pins["left"]), by_vertex.get(pins["right"]))
        edge = held if held in EDGES else None
        facts = TowelFacts(pins, corners, t.geometry(data), {s: float(tcp_pose(data, self.arms[s])[0][2])
                                                              for s in ARM_SIDES}, edge, list(self.slipped),
                            {p: float(v[p][2]) for p in pins.values() if p is not None})
        self.slipped = []
        return facts


def towel_conditions(f: TowelFacts) -> dict[str, bool]:
    """Which milestones hold now (the tracker makes them sticky and cumulative)."""
    held = f.held_edge is not None
    lifted = held and min(f.corners[c][2] for c in f.held_edge) > LIFTED_Z
    laid = held and f.partner_dist() < PAIR_TOL and max(f.corners[c][2] for c in f.held_edge) < LAID_Z
    return {"grasp": held, "lift": lifted, "fold": laid, "release": towel_success(f)}


def towel_success(f: TowelFacts) -> bool:
    """Folded in half, lying flat, nothing pinned, both grippers backed off above the towel."""
    return folded(f.geometry) and all(p is None for p in f.pins.values()) \
        and min(f.tcp_z.values()) > CLEAR_HEIGHT


def towel_on_floor(env: Any) -> str | None:
    """The towel family's `hopeless` hook: every vertex of the towel is below the table top, so it slid
    off the table (the scene has no floor, chi0.sim.family.OFF_TABLE_DEPTH) and cannot be folded."""
    if float(env.data.flexvert_xpos[:, 2].max()) < TABLE_Z - OFF_TABLE_DEPTH:
        return "towel_on_floor"
    return None


def towel_stage(f: TowelFacts, size: float) -> int:
    """0 grasp, 1 lift and spread, 2 fold, 3 release and smooth — from the scene alone."""
    if f.held_edge is not None:
        return 2 if f.partner_dist() < FOLD_BEGUN * size else 1
    if all(p is None for p in f.pins.values()) and max(f.geometry.pair_dist) < 2 * PAIR_TOL:
        return 3
    return 0


@dataclass
class TowelTracker(Tracker):
    """The rigid tasks' Tracker (score, retries, stage progress) on towel facts: milestones from
    the rubric (`towel_conditions`), stages from `towel_stage`, drops from slipped corners, attempts per arm."""

    size: float = 0.24

    def update(self, f: TowelFacts) -> None:  # type: ignore[override]
        cond = self.rubric.conditions(self.spec, f)
        self.observed.update(n for n, held in cond.items() if held)
        self.succeeded = cond[self.rubric.goal]
        names = list(self.spec.milestones)
        for i, name in enumerate(names):
            if cond[name] and name not in self.reached:
                self.reached.extend(m for m in names[: i + 1] if m not in self.reached)
        self.reached.sort(key=names.index)
        self.drops = list(f.slipped)
        self.raw_stage = towel_stage(f, self.size)
        self.stage = self.live.update(self.raw_stage, self.drops)  # debounced live, as the rigid tasks'
        self.steps_in_stage = self.live.steps_in_stage

    def note_gripper(self, data: mujoco.MjData, arms: dict[str, Any], objects: Any,
                     gripper_cmd: dict[str, float]) -> None:
        """Count a grasp attempt per arm each time its gripper command closes near the table (a re-grasp
        is a retry; the start pose's nearly closed fingers, high above, are not)."""
        for side, g in gripper_cmd.items():
            now_open = g > 0.5
            near = tcp_pose(data, arms[side])[0][2] < GRASP_NEAR_Z
            if self._gripper_open.get(side, True) and not now_open and near:
                self.attempts[side] = self.attempts.get(side, 0) + 1
            self._gripper_open[side] = now_open


class TowelFoldEnv(AlohaSimEnv):
    """The towel task. Same constructor as AlohaSimEnv (make_env builds it for towel_fold*)."""

    towel_config = TowelConfig()

    def _build_scene(self) -> None:
        self.model = build_model(self.towel_config)
        self.data = mujoco.MjData(self.model)
        self.arms = {side: arm_index(self.model, side) for side in ARM_SIDES}
        self.objects = {}
        self.towel = Towel(self.model, self.towel_config)
        self.reader = TowelReader(self.towel, self.arms)

    def _new_tracker(self) -> TowelTracker:
        return TowelTracker(self.spec_task, self.family.rubric, size=self.towel_config.size)

    def environment_state_dim(self) -> int:
        return 15

    def environment_state(self) -> np.ndarray:
        return self.towel.descriptor(self.data)

    def _default_state(self) -> None:
        """Arms at gym-aloha's start pose (with the init's joint noise); the towel flat and shifted
        (`default`, `wide`: also turned) or dropped crumpled from a tilted, raised pose (`ood`)."""
        self._reset_arms()
        (x_lo, x_hi), y_half, yaw_half = TOWEL_INITS[self.init]
        rng, s = self._rng, self.spec_task.x_sign
        off = np.array([s * rng.uniform(x_lo, x_hi), rng.uniform(-y_half, y_half)])
        yaw = s * rng.uniform(-yaw_half, yaw_half) if yaw_half > 0 else 0.0
        m, d = self.model, self.data
        if self.init == "ood":
            angle = rng.uniform(-np.pi, np.pi)
            angle = angle if s > 0 else np.pi - angle  # the mirror image of the fold line's direction
            flap = (angle, rng.uniform(*OOD_FLAP) * self.towel_config.size / 2)
            self.towel.place(d, off, yaw, tilt=rng.uniform(*OOD_TILT), lift=OOD_LIFT, flap=flap)
            mujoco.mj_forward(m, d)
            for _ in range(OOD_SETTLE_STEPS):
                mujoco.mj_step(m, d, nstep=10)
            d.time = 0.0
        else:
            self.towel.place(d, off, yaw)
        mujoco.mj_forward(m, d)

    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        for side in ARM_SIDES:  # pins are not physics state: closed grippers re-pin at the next step
            self.data.eq_active[self.towel.pin_eq[side]] = 0

    def apply_action(self, a: np.ndarray) -> None:
        super().apply_action(a)
        before = {s: self.towel.pinned(self.data, s) for s in ARM_SIDES}
        for side, v in self.towel.update_pins(self.data, self.arms):
            if before[side] is not None and self.data.flexvert_xpos[v][2] > SLIP_Z:
                name = next((c for c, i in self.towel.corner_ids.items() if i == v), f"vertex_{v}")
                self.reader.slipped.append(name)

    def _info(self) -> dict[str, Any]:
        info = super()._info()
        g = self.facts.geometry if self.facts is not None else self.towel.geometry(self.data)
        info.update(info_notes())
        info["fold_pair_dist"] = [float(x) for x in g.pair_dist]
        info["fold_area_ratio"] = float(g.area_ratio)
        return info
