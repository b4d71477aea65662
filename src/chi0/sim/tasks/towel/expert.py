"""The closed-loop scripted expert of `towel_fold`: fold the towel in half, slowly, as a person would.

Each arm grasps one corner of the edge nearest the robot; both lift the edge and hold it spread,
carry it in an arc over the towel, lay it on the far corners, hold it there a moment, let go and
back off. Every call re-derives the phase from the scene (pins, corner positions), so the expert
takes over from any state: a corner that slipped is grasped again, a lone held corner waits for
the other arm, a fold laid off its partner corners is picked up at the misplaced corner and laid
again (the heuristic-DAgger failure families of chi0.sim.tasks.towel.failures).

It reads vertex positions (privileged, as experts may). The slow speeds are deliberate: the
paper's garment episodes are long, and issue 18 asks for ≥ 15 s expert episodes.
"""

from __future__ import annotations

import numpy as np

from chi0.sim.expert import CLOSED, OPEN, ArmPlan, Expert, rot_y, rot_z
from chi0.sim.model import ARM_SIDES
from chi0.sim.tasks.towel.cloth import CORNERS, PAIR_TOL
from chi0.sim.tasks.towel.env import EDGES, FOLD_EDGES, TowelFoldEnv, towel_stage

GRASP_TCP_Z = 0.026  # the pitched fingertips touch the table with the TCP this high
HOVER = 0.06
LIFT_Z = 0.10
RETRACT_Z = 0.12
PITCH = np.deg2rad(80.0)
APPROACH_SPEED, DESCEND_SPEED, LIFT_SPEED, CARRY_SPEED, RETRACT_SPEED = 0.07, 0.025, 0.025, 0.035, 0.04
DWELL_GRASP, DWELL_SPREAD, DWELL_LAID = 20, 30, 30  # control steps held still (0.4-0.6 s)
LAY_TOL = 0.012  # m: a carried corner is laid when this close (xy) to its target
PLACED_TOL = 0.6 * PAIR_TOL  # a loose corner this close to its partner needs no more work
FULL_FOLD = 0.035  # m: a corner farther than this from its partner needs the two-arm lift-carry-lay
FOLDED = 0.10  # m: a towel whose pairs are all closer than this is folded (if badly): redo the laid edge
ADJUST_LIFT = 0.04
LAID_NEAR_Z = 0.03
STUCK_LOW = 150  # control steps low over the towel without reaching the goal: lay it where it is
MISS_AFTER, MISS_BACKOFF = 40, 25  # steps closed without a pin before backing off, and for how long


class TowelFoldExpert(Expert):
    """Scripted fold (see the module docstring). `stage` is the scene's stage (chi0.sim.tasks.towel.env)."""

    def __init__(self, env: TowelFoldEnv) -> None:
        if not isinstance(env, TowelFoldEnv):
            raise TypeError(f"TowelFoldExpert: expected a towel_fold env, got {type(env).__name__}")
        self.towel = env.towel
        super().__init__(env)

    def reset(self) -> None:
        super().reset()
        self.edge: tuple[str, str] | None = None
        self.dwell = {s: 0 for s in ARM_SIDES}
        self.lay = {s: 0 for s in ARM_SIDES}
        self.spread = 0
        self.lifted = False
        self.target: dict[str, np.ndarray] = {}
        self.lift_xy: dict[str, np.ndarray] = {}
        self.low = {s: 0 for s in ARM_SIDES}

    # ----------------------------------------------------------------- what to grasp
    def _choose_edge(self, corners: dict[str, np.ndarray]) -> tuple[str, str]:
        """The edge to carry: of a towel already (nearly) folded, the edge laid over; else the edge
        nearest the robot (lowest y), its left-arm corner being the one with the lower x."""
        g = self.towel.geometry(self.env.data)
        if max(g.pair_dist) < FOLDED:
            return ("near_left", "near_right") if g.axis == "y" else ("near_left", "far_left")
        best = None
        for a, b in FOLD_EDGES:
            if corners[a][0] > corners[b][0]:
                a, b = b, a
            y = (corners[a][1] + corners[b][1]) / 2
            if best is None or y < best[0]:
                best = (y, (a, b))
        return best[1]

    def _rot(self, side: str, target: np.ndarray) -> np.ndarray:
        d = target - self.base_pos(side)
        return rot_z(float(np.arctan2(d[1], d[0]))) @ rot_y(PITCH)

    # ----------------------------------------------------------------- plan
    def plan(self) -> dict[str, ArmPlan]:
        d = self.env.data
        v = d.flexvert_xpos
        corners = {c: v[self.towel.corner_ids[c]].copy() for c in CORNERS}
        pins = {s: self.towel.pinned(d, s) for s in ARM_SIDES}
        if self.edge is None or (all(p is None for p in pins.values()) and not self.target):
            self.edge = self._choose_edge(corners)
        partners = dict(zip(self.edge, EDGES[self.edge], strict=True))
        own = {"left": self.edge[0], "right": self.edge[1]}
        own_id = {s: self.towel.corner_ids[own[s]] for s in ARM_SIDES}
        holds = {s: pins[s] == own_id[s] for s in ARM_SIDES}
        gap = {s: float(np.linalg.norm((corners[own[s]] - corners[partners[own[s]]])[:2])) for s in ARM_SIDES}
        full = max(gap.values()) > FULL_FOLD or (self.lifted and all(holds.values()))
        plans = {}
        for s in ARM_SIDES:
            tcp, _ = self.ctl[s].measured()
            corner = corners[own[s]]
            if pins[s] is not None and not holds[s]:  # holding the wrong vertex: let go, rise
                self._approaching[s] = False
                plans[s] = ArmPlan(tcp + np.array([0.0, 0.0, 0.03]), self._rot(s, tcp), OPEN, speed=0.1)
            elif holds[s]:
                plans[s] = self._carry(s, tcp, corner, corners[partners[own[s]]], holds, full)
            elif gap[s] < PLACED_TOL and (not full or self.lay[s] > 0):
                self.target.pop(s, None)
                up = np.r_[tcp[:2], RETRACT_Z]
                plans[s] = ArmPlan(up, self._rot(s, up), OPEN, speed=RETRACT_SPEED)
            else:
                plans[s] = self._approach(s, tcp, corner)
        if not all(holds.values()):
            self.spread = 0
            if not any(holds.values()):
                self.lifted = False
                self.lift_xy = {}
        self._set_stage(towel_stage(self.env.reader.read(d) if self.env.facts is None else self.env.facts,
                                    self.towel.cfg.size))
        return plans

    def _approach(self, s: str, tcp: np.ndarray, corner: np.ndarray) -> ArmPlan:
        """Over the corner, down to the table, close (the pin takes the vertex between the pads)."""
        self.dwell[s] = 0
        self.lay[s] = 0
        if self.closing[s] > 0 and self.ctl[s].gripper > 0.5:
            self.closing[s] = 0
        if not self._approaching[s]:  # a new approach: an operator's aim may be off (chi0.sim.operators)
            self._approaching[s] = True
            err = self.approach_error(s) if self.approach_error is not None else None
            self.approach_offset[s] = np.zeros(2) if err is None else np.asarray(err, dtype=np.float64)
        grasp = np.r_[corner[:2] + self.approach_offset[s], max(corner[2], GRASP_TCP_Z)]
        hover = grasp + np.array([0.0, 0.0, HOVER])
        rot = self._rot(s, corner)
        if float(np.linalg.norm((tcp - grasp)[:2])) > 0.01:
            high = hover if tcp[2] > grasp[2] + 0.03 else np.r_[tcp[:2], hover[2]]
            return ArmPlan(hover if tcp[2] > grasp[2] + 0.03 else high, rot, OPEN, speed=APPROACH_SPEED)
        if self.closing[s] < 0:  # a closed gripper pinned nothing: open, rise, come back down
            self.closing[s] += 1
            return ArmPlan(hover, rot, OPEN, speed=DESCEND_SPEED)
        if tcp[2] > grasp[2] + 0.008 and self.closing[s] == 0:
            return ArmPlan(grasp, rot, OPEN, speed=DESCEND_SPEED)
        self.closing[s] += 1
        if self.closing[s] > MISS_AFTER:
            self.closing[s] = -MISS_BACKOFF
            self._approaching[s] = False
        return ArmPlan(grasp, rot, CLOSED, speed=0.02)

    def _carry(self, s: str, tcp: np.ndarray, corner: np.ndarray, partner: np.ndarray, holds: dict[str, bool],
               full: bool) -> ArmPlan:
        """Holding the own corner: wait for the other arm, lift and spread, arc over, lay, let go."""
        self.dwell[s] += 1
        self.closing[s] = 0
        self._approaching[s] = False
        hold_here = ArmPlan(tcp, self._rot(s, tcp), CLOSED, speed=0.02)
        if self.dwell[s] < DWELL_GRASP:
            return hold_here
        if full and not all(holds.values()):
            return hold_here  # the two-arm fold needs both corners
        if full and not self.lifted:
            if min(self.ctl[x].measured()[0][2] for x in ARM_SIDES) > LIFT_Z - 0.01:
                self.spread += 1
                if self.spread >= DWELL_SPREAD * 2:  # both arms count: two increments per step
                    self.lifted = True
            if s not in self.lift_xy:  # straight up from where the corner was grasped, pulled back 1 cm
                away = corner[:2] - partner[:2]
                self.lift_xy[s] = corner[:2] + 0.01 * away / max(float(np.linalg.norm(away)), 1e-6)
            up = np.r_[self.lift_xy[s], LIFT_Z]
            return ArmPlan(up, self._rot(s, up), CLOSED, speed=LIFT_SPEED)
        if s not in self.target:
            # The partner corner is remembered when the carry starts: the crease drags the lower half
            # ahead of the arriving corner, so aiming at where it is now would chase it.
            self.target[s] = partner[:2].copy()
        goal = self.target[s]
        low = tcp[2] < GRASP_TCP_Z + 0.006
        if corner[2] < LAID_NEAR_Z:
            goal = partner[:2]  # the last centimetres, low over the towel: aim at where the partner is now
        self.low[s] = self.low[s] + 1 if low else 0
        d_xy = corner[:2] - goal
        dist = float(np.linalg.norm(d_xy))
        edge = self.towel.cfg.size
        top = LIFT_Z if full else ADJUST_LIFT
        if low and (dist < LAY_TOL or self.low[s] > STUCK_LOW):  # laid (or as near as it gets: let the
            self.lay[s] += 1                                      # loose-corner adjustment finish it)
            others = [x for x in ARM_SIDES if x != s] if full else []
            if self.lay[s] > DWELL_LAID and all(self.lay[x] > DWELL_LAID for x in others):
                return ArmPlan(tcp, self._rot(s, tcp), OPEN, speed=0.02)
            # hold it down, still closing in on the goal (the arm lags its reference by a few mm)
            low = np.r_[tcp[:2] - d_xy, GRASP_TCP_Z - 0.004]
            return ArmPlan(low, self._rot(s, low), CLOSED, speed=0.01)
        frac = float(np.clip(dist / edge, 0.0, 1.0))
        step_xy = goal if dist < 0.05 else corner[:2] - 0.06 * d_xy / dist
        z = 0.008 + (top - 0.008) * np.sin(np.pi / 2 * frac) if dist > 0.015 else 0.008
        if not full and dist > 0.015:
            z = max(z, ADJUST_LIFT * 0.6)
        tgt = np.r_[step_xy, z]
        return ArmPlan(tgt, self._rot(s, tgt), CLOSED, speed=CARRY_SPEED)
