"""A square towel (MuJoCo flexcomp 2-D grid) on gym-aloha's table, a grasp-pin simplification,
a compact cloth descriptor, fold geometry and a closed-loop scripted fold expert.

Experimental (issue 18 §1): not a registered task. Why these modelling choices:
- Speed. The 8×8 grid with shell elasticity, 10 solver iterations and contacts only between
  the towel and one invisible table-top box (towel contype/conaffinity 2, everything else 1;
  no self-collision, no arm-towel contact) keeps the scene above 100 control steps per
  CPU-second. Edge equality constraints (inextensible edges) cost ~3× and are left off.
- Grasping. Parallel fingers on a 3 mm-radius cloth vertex are unreliable in any simulator.
  When a gripper closes with a towel vertex between its finger pads, a `connect` equality
  pins that vertex to the tool centre point until the gripper opens again (`info["grasp_pin"]`).
- No self-collision: the folded half may sink through the lower half onto the table; the fold
  is judged from corner positions and the covered area, which that does not change.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from chi0.sim.expert import ArmController, ArmPlan, rot_y, rot_z
from chi0.sim.model import (
    ARM_SIDES,
    N_SUBSTEPS,
    START_ARM_QPOS,
    START_FINGER,
    TCP_OFFSET,
    ArmIndex,
    _xml_path,
    arm_index,
    normalize_gripper,
    tcp_pose,
    unnormalize_gripper,
)

CORNERS = ("near_left", "near_right", "far_left", "far_right")  # near = low y, left = low x
TOWEL_CONTACT_BIT = 2
# the finger pads along the finger axis, relative to the TCP (pads span gripper_link x 0.064..0.154)
PAD_SPAN = (0.064 - TCP_OFFSET[0], 0.154 - TCP_OFFSET[0] + 0.005)
# a pinned vertex is held at the pad tips (not the TCP), so it can be laid on the table
PIN_ANCHOR = np.array([0.15, 0.0, 0.0])
GRASP_TCP_Z = 0.026  # the pitched fingertips touch the table with the TCP this high


@dataclass(frozen=True)
class TowelConfig:
    """Towel and solver settings; the defaults are the measured fast-and-stable choice."""

    grid: int = 8  # vertices per side (7 cells: the half-fold crease falls on row 3 or 4, see docs)
    size: float = 0.24  # m, side of the flat towel
    centre: tuple[float, float] = (0.0, 0.5)
    mass: float = 0.06  # kg
    young: float = 3e4  # Pa, membrane (stretch) elasticity
    poisson: float = 0.2
    thickness: float = 0.003
    damping: float = 0.002
    radius: float = 0.003  # vertex collision radius
    solver_iterations: int = 10
    ls_iterations: int = 5
    pin_reach: float = 0.015  # m: how far across the pad face a vertex may be to be pinned


def build_model(cfg: TowelConfig = TowelConfig()) -> mujoco.MjModel:
    """gym-aloha's transfer-cube scene without its cube, plus the towel and its contact box.

    Each arm gets one inactive `connect` equality (gripper_link -> a towel vertex); the grasp
    pin chooses the vertex at run time by rewriting eq_obj2id and eq_data.
    """
    spec = mujoco.MjSpec.from_file(_xml_path("transfer_cube"))
    spec.delete(spec.body("box"))
    for key in list(spec.keys):
        spec.delete(key)
    for light in spec.lights:
        light.castshadow = False
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.option.iterations = cfg.solver_iterations
    spec.option.ls_iterations = cfg.ls_iterations
    cx, cy = cfg.centre
    spec.worldbody.add_geom(name="towel_table", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.0, cy, -0.01],
                            size=[0.45, 0.35, 0.01], contype=TOWEL_CONTACT_BIT, conaffinity=TOWEL_CONTACT_BIT,
                            rgba=[0, 0, 0, 0], group=3)
    sp = cfg.size / (cfg.grid - 1)
    flex = f"""<mujoco><worldbody>
<flexcomp name="towel" type="grid" dim="2" count="{cfg.grid} {cfg.grid} 1" spacing="{sp} {sp} 0.05"
  pos="{cx} {cy} {cfg.radius + 0.001}" radius="{cfg.radius}" mass="{cfg.mass}" rgba="0.85 0.8 0.55 1">
  <contact contype="{TOWEL_CONTACT_BIT}" conaffinity="{TOWEL_CONTACT_BIT}" selfcollide="none" condim="3"
    friction="0.8" solref="0.01 1"/>
  <edge equality="false" damping="0.05"/>
  <elasticity young="{cfg.young}" poisson="{cfg.poisson}" thickness="{cfg.thickness}" damping="{cfg.damping}"
    elastic2d="stretch"/>
</flexcomp></worldbody></mujoco>"""
    spec.attach(mujoco.MjSpec.from_string(flex), frame=spec.worldbody.add_frame(), prefix="")
    for side in ARM_SIDES:
        eq = spec.add_equality(name=f"pin_{side}", type=mujoco.mjtEq.mjEQ_CONNECT,
                               objtype=mujoco.mjtObj.mjOBJ_BODY, name1=f"vx300s_{side}/gripper_link",
                               name2="towel_0")
        eq.active = False
        eq.data[:3] = PIN_ANCHOR
        eq.solref = [0.01, 1.0]
    return spec.compile()


@dataclass
class FoldGeometry:
    """What success is judged from (metres, fractions)."""

    pair_dist: tuple[float, float]  # |near_left - far_left|, |near_right - far_right| in xy
    area_ratio: float  # covered table area / flat towel area
    max_height: float  # highest vertex above the table
    corners: np.ndarray = field(repr=False)  # [4, 3]


class TowelScene:
    """The towel scene driven at gym-aloha's 50 Hz control, with the grasp pin applied every step.

    Action layout is the benchmark's: [left 6 joints, left gripper (0 closed .. 1 open), right ...].
    """

    def __init__(self, cfg: TowelConfig = TowelConfig()) -> None:
        self.cfg = cfg
        self.model = build_model(cfg)
        self.data = mujoco.MjData(self.model)
        self.arms: dict[str, ArmIndex] = {s: arm_index(self.model, s) for s in ARM_SIDES}
        m = self.model
        self.vert_body = m.flex_vertbodyid[m.flex_vertadr[0]: m.flex_vertadr[0] + m.flex_vertnum[0]].copy()
        self.pin_eq = {s: m.equality(f"pin_{s}").id for s in ARM_SIDES}
        mujoco.mj_forward(m, self.data)
        rest = self.verts()[:, :2]
        self.corner_ids = self._corner_ids(rest)
        self.elems = m.flex_elem[m.flex_elemdataadr[0]: m.flex_elemdataadr[0] + 3 * m.flex_elemnum[0]].reshape(-1, 3)
        self.step_count = 0

    @staticmethod
    def _corner_ids(xy: np.ndarray) -> dict[str, int]:
        sx = np.array([-1, 1, -1, 1])
        sy = np.array([-1, -1, 1, 1])
        return {name: int(np.argmax(sx[k] * xy[:, 0] + sy[k] * xy[:, 1])) for k, name in enumerate(CORNERS)}

    # ----------------------------------------------------------------- state
    def verts(self) -> np.ndarray:
        return self.data.flexvert_xpos.copy()

    def reset(self, init: str = "default", rng: np.random.Generator | None = None) -> None:
        """Arms at gym-aloha's start pose; towel flat and shifted (`default`, `wide`) or dropped
        crumpled from a random pose (`ood`)."""
        rng = rng if rng is not None else np.random.default_rng()
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for side in ARM_SIDES:
            arm = self.arms[side]
            d.qpos[arm.qpos] = START_ARM_QPOS
            d.qpos[arm.finger_qpos[0]], d.qpos[arm.finger_qpos[1]] = START_FINGER, -START_FINGER
            d.ctrl[arm.ctrl[:6]] = START_ARM_QPOS
            d.ctrl[arm.ctrl[6]], d.ctrl[arm.ctrl[7]] = START_FINGER, -START_FINGER
        for s in ARM_SIDES:
            d.eq_active[self.pin_eq[s]] = 0
        shift = {"default": 0.02, "wide": 0.05, "ood": 0.03}
        if init not in shift:
            raise ValueError(f"unknown init distribution {init!r}; expected default, wide or ood")
        off = rng.uniform(-shift[init], shift[init], size=2)
        yaw = rng.uniform(-np.deg2rad(15), np.deg2rad(15)) if init == "wide" else 0.0
        self._place_flat(off, yaw)
        if init == "ood":  # tilt, lift and drop: the towel lands crumpled
            self._place_flat(off, rng.uniform(-np.pi, np.pi), tilt=rng.uniform(0.6, 1.2), lift=0.15)
            for _ in range(60):
                mujoco.mj_step(m, d, nstep=N_SUBSTEPS)
        mujoco.mj_forward(m, d)
        self.step_count = 0

    def _place_flat(self, off: np.ndarray, yaw: float, tilt: float = 0.0, lift: float = 0.0) -> None:
        """Set vertex slide joints so the grid is rotated by yaw (and tilted about x) and shifted."""
        m, d = self.model, self.data
        for body in self.vert_body:
            jadr = m.body_jntadr[body]
            rest = m.body_pos[body].copy()  # flexcomp vertex bodies sit at their rest position
            local = rest - np.array([*self.cfg.centre, rest[2]])
            c, s = np.cos(yaw), np.sin(yaw)
            x, y = c * local[0] - s * local[1], s * local[0] + c * local[1]
            z = np.sin(tilt) * y + lift
            y = np.cos(tilt) * y
            target = np.array([x + off[0], y + off[1], z]) - local
            for k in range(3):
                d.qpos[m.jnt_qposadr[jadr + k]] = target[k]

    # ----------------------------------------------------------------- stepping
    def step(self, action: np.ndarray) -> None:
        d = self.data
        a = np.asarray(action, dtype=np.float64)
        for k, side in enumerate(ARM_SIDES):
            arm = self.arms[side]
            d.ctrl[arm.ctrl[:6]] = a[7 * k: 7 * k + 6]
            finger = unnormalize_gripper(a[7 * k + 6])
            d.ctrl[arm.ctrl[6]], d.ctrl[arm.ctrl[7]] = finger, -finger
        self._update_pins()
        mujoco.mj_step(self.model, d, nstep=N_SUBSTEPS)
        self.step_count += 1

    def gripper_closed(self, side: str) -> bool:
        return float(normalize_gripper(self.data.qpos[self.arms[side].finger_qpos[0]])) < 0.35

    def pinned(self, side: str) -> int | None:
        """The towel vertex pinned to this gripper, or None."""
        eq = self.pin_eq[side]
        if not self.data.eq_active[eq]:
            return None
        return int(np.nonzero(self.vert_body == self.model.eq_obj2id[eq])[0][0])

    def _update_pins(self) -> None:
        """The grasp simplification: closing with a vertex between the pads pins it; opening frees it."""
        m, d = self.model, self.data
        verts = d.flexvert_xpos
        for side in ARM_SIDES:
            eq = self.pin_eq[side]
            closed = self.gripper_closed(side)
            if d.eq_active[eq] and not closed:
                d.eq_active[eq] = 0
            elif not d.eq_active[eq] and closed:
                tcp, rot = tcp_pose(d, self.arms[side])
                local = (verts - tcp) @ rot  # gripper frame: x along the fingers, y across the pads
                inside = (local[:, 0] > PAD_SPAN[0]) & (local[:, 0] < PAD_SPAN[1]) \
                    & (np.abs(local[:, 1]) < 0.02) & (np.abs(local[:, 2]) < self.cfg.pin_reach)
                if inside.any():
                    v = int(np.argmin(np.where(inside, np.linalg.norm(local, axis=1), np.inf)))
                    m.eq_obj2id[eq] = self.vert_body[v]
                    m.eq_data[eq, 3:6] = 0.0
                    d.eq_active[eq] = 1

    # ----------------------------------------------------------------- observation and geometry
    def descriptor(self) -> np.ndarray:
        """The state-mode cloth descriptor: xyz of the four corners (CORNERS order) and the
        vertex centroid, 15 floats (instead of all vertices)."""
        v = self.data.flexvert_xpos
        corners = v[[self.corner_ids[c] for c in CORNERS]]
        return np.concatenate([corners.reshape(-1), v.mean(0)]).astype(np.float32)

    def covered_area(self, cell: float = 0.005) -> float:
        """Table area under the towel: its triangles rasterised onto a `cell` grid in xy."""
        v = self.data.flexvert_xpos[:, :2]
        tri = v[self.elems]  # [T, 3, 2]
        u = np.linspace(0, 1, 9)
        a, b = np.meshgrid(u, u)
        keep = a + b <= 1
        a, b = a[keep], b[keep]
        pts = tri[:, 0, None] + a[None, :, None] * (tri[:, 1] - tri[:, 0])[:, None] \
            + b[None, :, None] * (tri[:, 2] - tri[:, 0])[:, None]
        cells = np.unique(np.floor(pts.reshape(-1, 2) / cell).astype(np.int64), axis=0)
        return float(len(cells) * cell * cell)

    def geometry(self) -> FoldGeometry:
        v = self.data.flexvert_xpos
        c = v[[self.corner_ids[k] for k in CORNERS]]
        pair = (float(np.linalg.norm((c[0] - c[2])[:2])), float(np.linalg.norm((c[1] - c[3])[:2])))
        return FoldGeometry(pair, self.covered_area() / self._flat_area(), float(v[:, 2].max()), c)

    def _flat_area(self) -> float:
        return (self.cfg.size + 0.005) ** 2  # with the rasteriser's one-cell border


# Success thresholds (documented in docs/sim.md)
PAIR_TOL = 0.03  # each near corner within 3 cm (xy) of its far corner
AREA_RANGE = (0.4, 0.65)  # covered area / flat area, near one half
SETTLED_HEIGHT = 0.03  # no vertex higher than this: released and lying on the table


def folded(g: FoldGeometry) -> bool:
    return max(g.pair_dist) < PAIR_TOL and AREA_RANGE[0] <= g.area_ratio <= AREA_RANGE[1] \
        and g.max_height < SETTLED_HEIGHT


def info_notes() -> dict[str, Any]:
    return {"grasp_pin": "a gripper closing with a towel vertex between its finger pads pins that vertex "
                         "to the tool centre point with an equality constraint until it opens"}


class TowelFoldExpert:
    """Closed-loop fold: each arm grasps its near corner, both lift and pull the towel taut,
    carry the near edge over onto the far edge, lower, release, and lift away.

    Reads vertex positions (privileged, as experts may). Each call re-derives the phase from
    the scene (pins, corner positions), so it may take over from any state.
    Stages: 0 grasp two adjacent corners, 1 lift and spread, 2 fold onto the far edge,
    3 release and smooth (settle).
    """

    LIFT_Z = 0.10
    OVERSHOOT = 0.0  # m past the far corner where the near corner is laid
    PITCH = np.deg2rad(80.0)

    def __init__(self, scene: TowelScene) -> None:
        self.scene = scene
        self.ctl = {s: ArmController(scene, s) for s in ARM_SIDES}  # duck-typed: .model/.data/.arms
        self.own = {"left": "near_left", "right": "near_right"}
        self.goal = {"left": "far_left", "right": "far_right"}
        self.stage = 0
        self.released = {s: False for s in ARM_SIDES}
        self.fold_target: dict[str, np.ndarray] | None = None

    def _rot(self, side: str, target: np.ndarray) -> np.ndarray:
        base = self.scene.data.xpos[self.scene.arms[side].base_body]
        d = target - base
        return rot_z(float(np.arctan2(d[1], d[0]))) @ rot_y(self.PITCH)

    def act(self) -> np.ndarray:
        sc = self.scene
        v = sc.verts()
        corner = {k: v[sc.corner_ids[k]] for k in CORNERS}
        pinned = {s: sc.pinned(s) == sc.corner_ids[self.own[s]] for s in ARM_SIDES}
        plans = {}
        both = all(pinned.values())
        # the fold's outward direction: from the towel's centroid toward the far edge's midpoint
        far_mid = (corner["far_left"] + corner["far_right"])[:2] / 2
        out = far_mid - v[:, :2].mean(0)
        out /= max(float(np.linalg.norm(out)), 1e-6)
        # where each near corner is laid: OVERSHOOT past its far corner (negative: short of it)
        # The far corners are remembered when the fold starts: the crease drags the lower half
        # ahead of the arriving corner, so aiming at where they are now would chase them.
        if self.stage < 2 or self.fold_target is None:
            self.fold_target = {s: corner[self.goal[s]][:2] + self.OVERSHOOT * out for s in ARM_SIDES}
        drop = self.fold_target
        folded_far = all(np.linalg.norm(corner[self.own[s]][:2] - drop[s]) < 0.012 and corner[self.own[s]][2] < 0.015
                         for s in ARM_SIDES)
        for s in ARM_SIDES:
            c = self.ctl[s]
            tcp, _ = c.measured()
            own = corner[self.own[s]]
            if self.released[s]:
                up = tcp.copy()
                up[2] = 0.15
                plans[s] = ArmPlan(up, self._rot(s, up), 1.0, speed=0.1)
                continue
            if not pinned[s]:
                if sc.pinned(s) is not None:  # holding the wrong vertex: let go
                    plans[s] = ArmPlan(tcp + np.array([0.0, 0.0, 0.03]), self._rot(s, tcp), 1.0, speed=0.1)
                    continue
                grasp = np.r_[own[:2], max(own[2], GRASP_TCP_Z)]
                hover = grasp + np.array([0.0, 0.0, 0.06])
                horiz = float(np.linalg.norm((tcp - grasp)[:2]))
                if horiz > 0.01:
                    plans[s] = ArmPlan(hover, self._rot(s, own), 1.0, speed=0.15)
                elif tcp[2] > grasp[2] + 0.008:
                    plans[s] = ArmPlan(grasp, self._rot(s, own), 1.0, speed=0.08)
                else:
                    plans[s] = ArmPlan(grasp, self._rot(s, own), 0.0, speed=0.05)
                continue
            # holding its own corner
            if not both:  # wait for the other arm, holding the corner where it lies
                plans[s] = ArmPlan(tcp, self._rot(s, tcp), 0.0, speed=0.05)
                continue
            edge = self.scene.cfg.size
            # the near corner's target: over the far corner, with the span kept taut
            far_xy = drop[s]
            d_xy = own[:2] - far_xy
            dist = float(np.linalg.norm(d_xy))
            if folded_far and tcp[2] < GRASP_TCP_Z + 0.006:
                self.released[s] = True
                plans[s] = ArmPlan(tcp, self._rot(s, tcp), 1.0, speed=0.05)
                continue
            if self.stage < 2 and tcp[2] < self.LIFT_Z - 0.01:  # lift and spread: straight up, pulled back
                tgt = np.r_[own[:2] + 0.01 * d_xy / max(dist, 1e-6), self.LIFT_Z]
                plans[s] = ArmPlan(tgt, self._rot(s, tgt), 0.0, speed=0.08)
                continue
            # fold: arc over the far edge, height shrinking with the remaining distance
            frac = np.clip(dist / edge, 0.0, 1.0)
            step_xy = far_xy if dist < 0.05 else own[:2] - 0.06 * d_xy / dist
            z = 0.008 + (self.LIFT_Z - 0.008) * np.sin(np.pi / 2 * frac) if dist > 0.015 else 0.008
            tgt = np.r_[step_xy, z]
            plans[s] = ArmPlan(tgt, self._rot(s, tgt), 0.0, speed=0.08)
        self._update_stage(corner, pinned)
        return np.concatenate([self.ctl[s].step(plans[s]) for s in ARM_SIDES]).astype(np.float32)

    def _update_stage(self, corner: dict[str, np.ndarray], pinned: dict[str, bool]) -> None:
        if self.stage == 0 and all(pinned.values()):
            self.stage = 1
        if self.stage == 1 and min(corner[self.own[s]][2] for s in ARM_SIDES) > self.LIFT_Z - 0.045:
            self.stage = 2
        if self.stage == 2 and any(self.released.values()):
            self.stage = 3
