"""Demonstrators of uneven quality: operator profiles over the scripted expert.

χ0 starts from human teleoperation, and humans differ: robomimic's multi-human datasets rate
their operators "better", "okay" and "worse". A flawless scripted expert gives Stage Advantage
nothing to choose between, so `Operator` degrades the expert the way people do:

- **speed**: the plan is stretched in time (the expert's reference moves at `speed` × its pace);
- **hesitation**: pauses, during which the last command is held;
- **tremor**: temporally correlated (AR(1)) noise on the arm joint commands;
- **approach errors**: a grasp approach aimed off the object by a few cm, so the grasp closes on
  nothing (or on an edge) and the expert's closed loop backs off and grasps again (a retry);
- **drops**: the hand opens while carrying; the object falls and the expert recovers it.

Each profile is a distribution: the per-episode pace is drawn from a range and events occur
at random times, all from a generator seeded by the episode seed (the environment's own
generator is untouched, so the initial state of a seed is the same for every profile).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from chi0.sim.expert import Expert
from chi0.sim.model import ARM_SIDES, CONTROL_HZ

DT = 1.0 / CONTROL_HZ
OPERATOR_TIME_FACTOR = 2
"""Operators are slower than the expert: without an explicit limit their episodes get this many
times the task's `max_steps` (in `sim collect` and `expert_rollouts` alike)."""


@dataclass(frozen=True)
class OperatorProfile:
    """One kind of operator: ranges and rates its episodes are drawn from."""

    name: str
    speed: tuple[float, float]  # pace of the plan relative to the expert's (per episode, uniform)
    hesitation_per_s: float  # rate of pauses (Poisson, per second of acting)
    hesitation_s: tuple[float, float]  # pause length (uniform)
    tremor_rad: float  # stationary std of the joint-command tremor
    tremor_corr_s: float  # its correlation time
    approach_error_prob: float  # chance that a grasp approach is aimed off the object
    approach_error_m: tuple[float, float]  # horizontal size of that error
    drop_per_s: float  # rate of letting go while carrying an object in the air
    drop_open_s: float = 0.3  # how long the hand stays open after a drop


PROFILES: dict[str, OperatorProfile] = {
    "better": OperatorProfile("better", speed=(0.9, 1.1), hesitation_per_s=0.05, hesitation_s=(0.1, 0.3),
                              tremor_rad=0.002, tremor_corr_s=0.2, approach_error_prob=0.05,
                              approach_error_m=(0.03, 0.045), drop_per_s=0.0),
    "okay": OperatorProfile("okay", speed=(0.7, 0.9), hesitation_per_s=0.15, hesitation_s=(0.2, 0.5),
                            tremor_rad=0.004, tremor_corr_s=0.3, approach_error_prob=0.2,
                            approach_error_m=(0.03, 0.05), drop_per_s=0.05),
    "worse": OperatorProfile("worse", speed=(0.5, 0.75), hesitation_per_s=0.3, hesitation_s=(0.3, 0.8),
                             tremor_rad=0.008, tremor_corr_s=0.4, approach_error_prob=0.45,
                             approach_error_m=(0.03, 0.06), drop_per_s=0.15),
}
OPERATORS: tuple[str, ...] = tuple(PROFILES)  # the per-frame `operator_index` column indexes this


def parse_mixture(text: str | Mapping[str, float] | None) -> dict[str, float]:
    """`"better:0.3,okay:0.4,worse:0.3"` -> {name: weight}, weights normalised to sum to 1."""
    if text is None or text == "":
        return {}
    if isinstance(text, Mapping):
        items = [(str(k), float(v)) for k, v in text.items()]
    else:
        items = []
        for part in str(text).split(","):
            name, _, w = part.partition(":")
            name = name.strip()
            try:
                weight = float(w) if w.strip() else 1.0
            except ValueError:
                raise ValueError(f"operators: weight {w!r} of {name!r} is not a number") from None
            items.append((name, weight))
    out: dict[str, float] = {}
    for name, weight in items:
        if name not in PROFILES:
            raise KeyError(f"operators: unknown profile {name!r}; expected some of {', '.join(OPERATORS)}")
        if not weight >= 0:
            raise ValueError(f"operators: weight of {name!r} is {weight}, expected >= 0")
        out[name] = out.get(name, 0.0) + weight
    total = sum(out.values())
    if total <= 0:
        raise ValueError("operators: the weights sum to 0")
    return {k: v / total for k, v in out.items()}


def assign_operators(mixture: Mapping[str, float], episodes: int) -> list[str]:
    """A profile per episode in the mixture's proportions, deterministically (largest deficit
    first), so counts match the weights as closely as integers allow, whatever the workers."""
    names = list(mixture)
    counts = dict.fromkeys(names, 0)
    out = []
    for i in range(episodes):
        name = max(names, key=lambda n: (mixture[n] * (i + 1) - counts[n], -names.index(n)))
        counts[name] += 1
        out.append(name)
    return out


@dataclass
class OperatorLog:
    """What an operator did in one episode (recorded in the episode metadata)."""

    profile: str
    speed: float
    pauses: int = 0
    pause_steps: int = 0
    approach_errors: int = 0
    drops: int = 0
    events: list[tuple[int, str]] = field(default_factory=list)

    def to_info(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("events")
        return {f"operator_{k}" if k != "profile" else "operator": v for k, v in d.items()}


class Operator:
    """Drives an `Expert` as an operator of `profile` would. Same interface as the expert:
    `act()`, `stage`, `phase`, `reset()`."""

    def __init__(self, expert: Expert, profile: OperatorProfile | str, seed: int | None = None) -> None:
        self.expert = expert
        self.profile = PROFILES[profile] if isinstance(profile, str) else profile
        self.rng = np.random.default_rng([0x0BE7A70, 0 if seed is None else int(seed)])
        p = self.profile
        self.log = OperatorLog(p.name, float(self.rng.uniform(*p.speed)))
        expert.speed_scale = self.log.speed
        expert.approach_error = self._aim
        self._rho = float(np.exp(-DT / max(p.tremor_corr_s, 1e-6)))
        self._tremor = np.zeros((2, 6))
        self._pause_left = 0
        self._drop_left = {side: 0 for side in ARM_SIDES}
        self._last: np.ndarray | None = None
        self._t = 0

    # the expert's readable state passes through
    @property
    def stage(self) -> int:
        return self.expert.stage

    @property
    def phase(self) -> str:
        return "hesitate" if self._pause_left > 0 else self.expert.phase

    def reset(self) -> None:
        self.expert.reset()
        self._last = None

    def _note(self, what: str) -> None:
        self.log.events.append((self._t, what))

    def _aim(self, side: str) -> np.ndarray:
        """The error of a new grasp approach (the expert asks at the start of each one)."""
        p = self.profile
        if self.rng.random() >= p.approach_error_prob:
            return np.zeros(2)
        ang = self.rng.uniform(0, 2 * np.pi)
        self.log.approach_errors += 1
        self._note(f"approach_error:{side}")
        return self.rng.uniform(*p.approach_error_m) * np.array([np.cos(ang), np.sin(ang)])

    def _carrying(self, side: str) -> bool:
        env = self.expert.env
        f = env.facts
        if f is None or env.tracker.succeeded:
            return False
        return f.carrying(side)  # each family's facts say it (towel_fold: a pinned corner in the air)

    def act(self) -> np.ndarray:
        p, ex = self.profile, self.expert
        self._t += 1
        if self._pause_left > 0 and self._last is not None:
            self._pause_left -= 1
            return self._last.copy()
        if self._last is not None and self.rng.random() < p.hesitation_per_s * DT:
            n = round(self.rng.uniform(*p.hesitation_s) * CONTROL_HZ)
            if n > 0:
                self._pause_left = n - 1
                self.log.pauses += 1
                self.log.pause_steps += n
                self._note("pause")
                return self._last.copy()
        for side in ARM_SIDES:
            if self._drop_left[side] == 0 and p.drop_per_s > 0 and self._carrying(side) \
                    and self.rng.random() < p.drop_per_s * DT:
                self._drop_left[side] = max(1, round(p.drop_open_s * CONTROL_HZ))
                self.log.drops += 1
                self._note(f"drop:{side}")
        a = ex.act().astype(np.float64)
        if p.tremor_rad > 0:
            noise = self.rng.normal(0.0, p.tremor_rad * np.sqrt(1 - self._rho ** 2), size=(2, 6))
            self._tremor = self._rho * self._tremor + noise
            a[0:6] += self._tremor[0]
            a[7:13] += self._tremor[1]
        for k, side in enumerate(ARM_SIDES):
            if self._drop_left[side] > 0:
                self._drop_left[side] -= 1
                ex.ctl[side].gripper = 1.0  # the hand opened: the expert's own state follows
                a[7 * k + 6] = 1.0
        lo, hi = ex.env.action_space.low, ex.env.action_space.high
        self._last = np.clip(a, lo, hi).astype(np.float32)
        return self._last.copy()
