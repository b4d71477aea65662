"""The towel of `towel_fold`: a MuJoCo flexcomp 2-D grid on gym-aloha's table, the grasp-pin
simplification, the compact cloth descriptor, fold geometry, success and vertex-state mirroring.

Why these modelling choices (measured, see docs/sim.md "towel_fold"):
- An odd grid (9×9). A fold exactly in half needs a vertex row on the crease: on an 8×8 grid
  the crease falls between rows 3 and 4 and every fold ends one spacing (3.4 cm) off.
- Stability. Flex elasticity is an explicit passive force, so the stiffest stable membrane is
  set by the per-vertex mass and the 2 ms step: 80 g over 81 vertices with Young 3·10⁴ Pa is
  stable (60 g diverged at the first lift); more elastic damping makes it diverge, not calmer.
- Contacts only between the towel and one invisible, 20 cm thick table-top box (contype /
  conaffinity bit 2; no self-collision, no arm-towel contact). A thin box let pressed vertices
  tunnel through the table; a soft contact (solref 0.01) let them sink 1 cm and the fold crept.
- Grasping. Parallel fingers on a 3 mm-radius cloth vertex are unreliable in any simulator.
  When a gripper closes with a towel vertex between its finger pads, a `connect` equality pins
  that vertex to the pad tips until the gripper opens again (`info["grasp_pin"]`).
- No self-collision: the folded half may lie through the lower half on the table; the fold is
  judged from corner positions and the covered area, which that does not change.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from chi0.sim.model import ARM_SIDES, TCP_OFFSET, ArmIndex, aloha_xml, normalize_gripper, tcp_pose

CORNERS = ("near_left", "near_right", "far_left", "far_right")  # at rest: near = low y, left = low x
TOWEL_CONTACT_BIT = 2
# the finger pads along the finger axis, relative to the TCP (pads span gripper_link x 0.064..0.154)
PAD_SPAN = (0.064 - TCP_OFFSET[0], 0.154 - TCP_OFFSET[0] + 0.005)
# a pinned vertex is held at the pad tips (not the TCP), so it can be laid on the table
PIN_ANCHOR = np.array([0.15, 0.0, 0.0])
GRIPPER_CLOSED_BELOW = 0.35  # normalised finger opening under which a gripper counts as closed

# Success (docs/sim.md): each corner within PAIR_TOL (xy) of its partner across the fold, covered
# area near half the flat area, everything lying down, both grippers open and clear of the towel.
PAIR_TOL = 0.03
AREA_RANGE = (0.40, 0.65)
SETTLED_HEIGHT = 0.03
CLEAR_HEIGHT = 0.06
DESCRIPTOR_SIZE = 15  # xyz of the four corners and of the centroid
RASTER_HALF = 0.4  # m: the covered-area raster spans the table this far around the towel's rest centre  # both TCPs this high above the table: the arms have let go and backed off


@dataclass(frozen=True)
class TowelConfig:
    """Towel and solver settings; the defaults are the measured stable choice (docs/sim.md)."""

    grid: int = 9  # vertices per side; odd, so a vertex row lies on the half-fold crease
    size: float = 0.24  # m, side of the flat towel
    centre: tuple[float, float] = (0.0, 0.5)  # rest position (x = 0: the mirror plane)
    mass: float = 0.08  # kg
    young: float = 3e4  # Pa, membrane (stretch) elasticity
    poisson: float = 0.2
    thickness: float = 0.003
    damping: float = 0.002
    radius: float = 0.003  # vertex collision radius
    edge_damping: float = 0.05
    contact_solref: float = 0.005  # towel-table contact time constant (s)
    solver_iterations: int = 10
    ls_iterations: int = 5
    pin_reach: float = 0.015  # m: how far across the pad face a vertex may be to be pinned

    @property
    def spacing(self) -> float:
        return self.size / (self.grid - 1)


def build_model(cfg: TowelConfig = TowelConfig()) -> mujoco.MjModel:
    """gym-aloha's transfer-cube scene without its cube, plus the towel and its contact box.

    Each arm gets one inactive `connect` equality (gripper_link -> a towel vertex); the grasp
    pin chooses the vertex at run time by rewriting eq_obj2id.
    """
    if cfg.grid < 3 or cfg.grid % 2 == 0:
        raise ValueError(f"TowelConfig.grid={cfg.grid}: expected an odd number >= 3 (a vertex row on the crease)")
    spec = mujoco.MjSpec.from_file(aloha_xml("transfer_cube"))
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
    spec.worldbody.add_geom(name="towel_table", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.0, cy, -0.1],
                            size=[0.45, 0.35, 0.1], contype=TOWEL_CONTACT_BIT, conaffinity=TOWEL_CONTACT_BIT,
                            rgba=[0, 0, 0, 0], group=3)
    sp = cfg.spacing
    flex = f"""<mujoco><worldbody>
<flexcomp name="towel" type="grid" dim="2" count="{cfg.grid} {cfg.grid} 1" spacing="{sp} {sp} 0.05"
  pos="{cx} {cy} {cfg.radius + 0.001}" radius="{cfg.radius}" mass="{cfg.mass}" rgba="0.85 0.8 0.55 1">
  <contact contype="{TOWEL_CONTACT_BIT}" conaffinity="{TOWEL_CONTACT_BIT}" selfcollide="none" condim="3"
    friction="0.8" solref="{cfg.contact_solref} 1"/>
  <edge equality="false" damping="{cfg.edge_damping}"/>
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
    model = spec.compile()
    if model.nmat:
        model.mat_reflectance[:] = 0.0
    return model


@dataclass
class FoldGeometry:
    """What success is judged from (metres, fractions)."""

    pair_dist: tuple[float, float]  # xy distance of each corner to its partner across the fold
    area_ratio: float  # covered table area / flat towel area
    max_height: float  # highest vertex above the table
    corners: np.ndarray = field(repr=False)  # [4, 3] in CORNERS order
    axis: str = "y"  # "y": near corners laid on far ones; "x": left corners on right ones


class Towel:
    """The towel inside one MjModel: vertex bodies and joints, corners, pins, descriptor, geometry."""

    def __init__(self, model: mujoco.MjModel, cfg: TowelConfig) -> None:
        self.model, self.cfg = model, cfg
        m = model
        start, n = int(m.flex_vertadr[0]), int(m.flex_vertnum[0])
        self.vert_body = m.flex_vertbodyid[start: start + n].copy()
        self.qpos_adr = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in self.vert_body])
        self.dof_adr = np.array([m.jnt_dofadr[m.body_jntadr[b]] for b in self.vert_body])
        self.qpos_slice = slice(int(self.qpos_adr[0]), int(self.qpos_adr[-1]) + 3)
        self.dof_slice = slice(int(self.dof_adr[0]), int(self.dof_adr[-1]) + 3)
        if self.qpos_slice.stop - self.qpos_slice.start != 3 * n:
            raise ValueError("towel: vertex joints are not 3 contiguous slides per vertex")
        self.rest = m.body_pos[self.vert_body].copy()  # vertex bodies sit at their rest positions
        self.pin_eq = {s: m.equality(f"pin_{s}").id for s in ARM_SIDES}
        xy = self.rest[:, :2]
        sx, sy = np.array([-1, 1, -1, 1]), np.array([-1, -1, 1, 1])
        self.corner_ids = {c: int(np.argmax(sx[k] * xy[:, 0] + sy[k] * xy[:, 1])) for k, c in enumerate(CORNERS)}
        self.is_corner = np.zeros(len(self.rest), dtype=bool)
        self.is_corner[list(self.corner_ids.values())] = True
        # the mirror image (x -> -x about the rest centre) of each vertex
        mirrored = self.rest * np.array([-1.0, 1.0, 1.0]) + np.array([2 * cfg.centre[0], 0.0, 0.0])
        self.mirror_perm = np.array([int(np.argmin(np.linalg.norm(self.rest - p, axis=1))) for p in mirrored])
        adr = int(m.flex_elemdataadr[0])
        self.elems = m.flex_elem[adr: adr + 3 * int(m.flex_elemnum[0])].reshape(-1, 3)

    # ----------------------------------------------------------------- state
    def verts(self, data: mujoco.MjData) -> np.ndarray:
        return data.flexvert_xpos.copy()

    def place(self, data: mujoco.MjData, off: np.ndarray, yaw: float = 0.0, tilt: float = 0.0,
              lift: float = 0.0, flap: tuple[float, float] | None = None) -> None:
        """Set the vertex slides so the grid is rotated by `yaw`, tilted about x and shifted.

        `flap` = (angle, offset): the part of the towel beyond the line at `offset` (m from the
        centre) along direction `angle` is folded back over that line, lying 1 cm above the rest
        (a corner or edge flipped over: what a dropped towel looks like)."""
        local = self.rest - np.array([*self.cfg.centre, 0.0])
        if flap is not None:
            n = np.array([np.cos(flap[0]), np.sin(flap[0])])
            depth = local[:, :2] @ n - flap[1]
            over = depth > 0
            local = local.copy()
            local[over, :2] -= 2 * depth[over, None] * n[None, :]
            local[over, 2] += 0.01
        c, s = np.cos(yaw), np.sin(yaw)
        x, y = c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]
        z = np.sin(tilt) * y + lift
        y = np.cos(tilt) * y
        target = np.stack([x + off[0], y + off[1], local[:, 2] + z], axis=1)
        data.qpos[self.qpos_slice] = (target - (self.rest - np.array([*self.cfg.centre, 0.0]))).reshape(-1)
        data.qvel[self.dof_slice] = 0.0

    def mirror_vertex_state(self, q: np.ndarray) -> np.ndarray:
        """Mirror a [3·N] vertex slide vector (qpos or qvel) through x = centre_x: vertex i takes the
        negated-x displacement of its mirror image."""
        v = np.asarray(q, dtype=np.float64).reshape(-1, 3)[self.mirror_perm].copy()
        v[:, 0] *= -1.0
        return v.reshape(-1)

    # ----------------------------------------------------------------- grasp pin
    def pinned(self, data: mujoco.MjData, side: str) -> int | None:
        """The towel vertex pinned to this gripper, or None."""
        eq = self.pin_eq[side]
        if not data.eq_active[eq]:
            return None
        return int(np.nonzero(self.vert_body == self.model.eq_obj2id[eq])[0][0])

    def update_pins(self, data: mujoco.MjData, arms: dict[str, ArmIndex]) -> list[tuple[str, int]]:
        """The grasp simplification: closing with a vertex between the pads pins it; opening frees it.
        Returns the (side, vertex) pins released this call."""
        m = self.model
        verts = data.flexvert_xpos
        released = []
        for side in ARM_SIDES:
            eq = self.pin_eq[side]
            arm = arms[side]
            closed = float(normalize_gripper(data.qpos[arm.finger_qpos[0]])) < GRIPPER_CLOSED_BELOW
            # opening is judged from the command: fingers pressed on the table may not spread at once
            opening = float(normalize_gripper(data.ctrl[arm.ctrl[6]])) >= GRIPPER_CLOSED_BELOW
            if data.eq_active[eq] and (opening or not closed):
                released.append((side, int(self.pinned(data, side))))
                data.eq_active[eq] = 0
            elif not data.eq_active[eq] and closed and not opening:
                tcp, rot = tcp_pose(data, arm)
                local = (verts - tcp) @ rot  # gripper frame: x along the fingers, y across the pads
                inside = (local[:, 0] > PAD_SPAN[0]) & (local[:, 0] < PAD_SPAN[1]) \
                    & (np.abs(local[:, 1]) < 0.02) & (np.abs(local[:, 2]) < self.cfg.pin_reach)
                if inside.any():
                    # A pinch that spans a free corner takes that corner, not the layer under it or a
                    # bunched neighbour nearer the pad centre (the layers do not collide here).
                    if (inside & self.is_corner).any():
                        inside &= self.is_corner
                    v = int(np.argmin(np.where(inside, np.linalg.norm(local, axis=1), np.inf)))
                    m.eq_obj2id[eq] = self.vert_body[v]
                    m.eq_data[eq, 3:6] = 0.0
                    data.eq_active[eq] = 1
        return released

    def restore_pins(self, data: mujoco.MjData, pins: dict[str, int | None]) -> None:
        """Re-create pins (side -> vertex) after a state restore: eq_obj2id lives in the model."""
        for side, v in pins.items():
            eq = self.pin_eq[side]
            data.eq_active[eq] = 0 if v is None else 1
            if v is not None:
                self.model.eq_obj2id[eq] = self.vert_body[int(v)]
                self.model.eq_data[eq, 3:6] = 0.0

    # ----------------------------------------------------------------- observation and geometry
    def descriptor(self, data: mujoco.MjData) -> np.ndarray:
        """The state-mode cloth descriptor: xyz of the four corners (CORNERS order) and the vertex
        centroid, 15 floats (instead of all vertices)."""
        v = data.flexvert_xpos
        corners = v[[self.corner_ids[c] for c in CORNERS]]
        return np.concatenate([corners.reshape(-1), v.mean(0)]).astype(np.float32)

    def covered_area(self, data: mujoco.MjData, cell: float = 0.005) -> float:
        """Table area under the towel: its triangles rasterised onto a `cell` grid in xy."""
        tri = data.flexvert_xpos[:, :2][self.elems]  # [T, 3, 2]
        u = np.linspace(0, 1, 9)
        a, b = np.meshgrid(u, u)
        keep = a + b <= 1
        a, b = a[keep], b[keep]
        pts = tri[:, 0, None] + a[None, :, None] * (tri[:, 1] - tri[:, 0])[:, None] \
            + b[None, :, None] * (tri[:, 2] - tri[:, 0])[:, None]
        # mark cells of a fixed raster over the table (not np.unique's sort: that was 80 % of a step)
        lo = np.array([self.cfg.centre[0] - RASTER_HALF, self.cfg.centre[1] - RASTER_HALF])
        n = round(2 * RASTER_HALF / cell)
        ij = np.clip(np.floor((pts.reshape(-1, 2) - lo) / cell).astype(np.int64), 0, n - 1)
        hit = np.zeros(n * n, dtype=bool)
        hit[ij[:, 0] * n + ij[:, 1]] = True
        return float(np.count_nonzero(hit) * cell * cell)

    def flat_area(self, cell: float = 0.005) -> float:
        return (self.cfg.size + cell) ** 2  # with the rasteriser's one-cell border

    def geometry(self, data: mujoco.MjData) -> FoldGeometry:
        """Fold geometry along whichever axis pairs the corners better (a towel turned by 90° folds
        left onto right)."""
        v = data.flexvert_xpos
        c = v[[self.corner_ids[k] for k in CORNERS]]
        pairs = {"y": ((0, 2), (1, 3)), "x": ((0, 1), (2, 3))}
        dist = {ax: tuple(float(np.linalg.norm((c[i] - c[j])[:2])) for i, j in pp) for ax, pp in pairs.items()}
        axis = min(dist, key=lambda ax: max(dist[ax]))
        return FoldGeometry(dist[axis], self.covered_area(data) / self.flat_area(), float(v[:, 2].max()), c, axis)


def folded(g: FoldGeometry) -> bool:
    """The towel lies folded in half (corner pairs, area, flat): success before the release test."""
    return max(g.pair_dist) < PAIR_TOL and AREA_RANGE[0] <= g.area_ratio <= AREA_RANGE[1] \
        and g.max_height < SETTLED_HEIGHT


def info_notes() -> dict[str, Any]:
    return {"grasp_pin": "simplified grasp: a gripper closing with a towel vertex between its finger pads pins "
                         "that vertex to the pad tips with an equality constraint until it opens"}


@functools.cache
def _default_towel() -> Towel:
    return Towel(build_model(TowelConfig()), TowelConfig())


def mirror_towel_vertices(values: np.ndarray) -> np.ndarray:
    """Mirror the default towel's [3·N] vertex slides (qpos or qvel) through x = 0."""
    return _default_towel().mirror_vertex_state(values)


def mirror_descriptor(values: np.ndarray) -> np.ndarray:
    """Mirror `[..., 15]` cloth descriptors through x = 0: left and right corners swap, x flips."""
    v = np.array(values, dtype=np.float32, copy=True).reshape(*np.shape(values)[:-1], 5, 3)
    v = v[..., [1, 0, 3, 2, 4], :]  # near_left <-> near_right, far_left <-> far_right, centroid
    v[..., 0] *= -1.0
    return v.reshape(np.shape(values))
