"""What a task is, below every family: `TaskSpec`, the init distributions and the shared samplers.

A task family (chi0.sim.tasks) defines its two tasks, the original and its mirror image, with
`task_pair`. A mirrored task is the same task reflected through the plane x = 0: objects are
sampled at mirrored x and, where the family says so, the arms swap roles (in `transfer_cube` the
right arm picks and hands over to the left; in `transfer_cube_mirrored` the left arm picks). The
model, cameras and joint layout are unchanged, so a mirrored episode is a plain episode of the
mirrored task.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

TABLE_Z = 0.0
LIFT_MARGIN = 0.02  # an object counts as lifted when this far above its resting height
INITS = ("default", "wide", "ood")

Region = tuple[float, float, float, float]  # (x_lo, x_hi, y_lo, y_hi) in the ORIGINAL (unmirrored) frame


@dataclass(frozen=True)
class TaskSpec:
    name: str
    base: str  # the task family's name (chi0.sim.tasks.FAMILIES)
    mirrored: bool
    objects: tuple[str, ...]  # body names, in environment_state order
    roles: dict[str, str]  # role -> arm side
    milestones: dict[str, int]  # ordered name -> credit, sums to 100
    num_stages: int
    max_steps: int  # a trial's limit: >= 1.5x the mean kept mixed-operator demonstration (docs/sim.md "Trial limits")
    nominal_stage_steps: tuple[int, ...]  # typical expert steps per stage, for online progress
    prompt: str = ""  # the language instruction recorded as each frame's `task` and given to policies
    regions: Mapping[str, Mapping[str, Region]] = field(default_factory=dict)  # object -> init -> region
    rest_z: Mapping[str, float] = field(default_factory=dict)  # object -> resting height of its centre
    min_object_gap: float = 0.0  # sampled object centres at least this far apart (resampled otherwise)
    operator_max_steps: int | None = None
    """An operator's demonstration limit (None: OPERATOR_TIME_FACTOR x max_steps). Fixed on its own, so the
    demonstrations a trial limit is sized from do not change when the trial limit does."""

    def operator_limit(self, factor: int) -> int:
        return self.operator_max_steps if self.operator_max_steps is not None else factor * self.max_steps

    @property
    def x_sign(self) -> float:
        """+1 for the original task (picker / peg arm on the right, x > 0), -1 mirrored."""
        return -1.0 if self.mirrored else 1.0


_SWAP = {"left": "right", "right": "left"}


def task_pair(base: str, *, roles: Mapping[str, str], prompts: tuple[str, str], milestones: Mapping[str, int],
              swap_roles: bool = True, **fields: object) -> tuple[TaskSpec, TaskSpec]:
    """A family's two tasks: `base` and `base_mirrored` (roles swapped sides unless `swap_roles` is off)."""
    mirrored_roles = {r: _SWAP[s] for r, s in roles.items()} if swap_roles else dict(roles)
    return (TaskSpec(base, base, False, roles=dict(roles), milestones=dict(milestones), prompt=prompts[0],
                     **fields),  # type: ignore[arg-type]
            TaskSpec(f"{base}_mirrored", base, True, roles=mirrored_roles, milestones=dict(milestones),
                     prompt=prompts[1], **fields))  # type: ignore[arg-type]


def check_init(init: str) -> str:
    if init not in INITS:
        raise ValueError(f"unknown init distribution {init!r}; expected one of {', '.join(INITS)}")
    return init


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


_MAX_YAW = {"default": 0.0, "wide": np.deg2rad(20), "ood": np.deg2rad(35)}
_ARM_NOISE = {"default": 0.0, "wide": 0.04, "ood": 0.1}


def sample_object_poses(spec: TaskSpec, init: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Object poses (pos + wxyz quat) from the task's `init` distribution (`spec.regions`).

    `default` is gym-aloha's distribution (uniform box, no yaw). `wide` enlarges the box and
    adds yaw. `ood` samples only OUTSIDE the wide box (a ring around it) with larger yaw, so
    its support is disjoint from what default/wide demonstrations cover.
    """
    check_init(init)
    for _ in range(100):
        poses = _sample_once(spec, init, rng)
        xy = np.array([p[:2] for p in poses.values()])
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
        if gaps.min() >= spec.min_object_gap:
            return poses
    raise RuntimeError(f"{spec.name}: could not place the objects {spec.min_object_gap} m apart")


def _sample_once(spec: TaskSpec, init: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    poses = {}
    for obj, regions in spec.regions.items():
        if init == "ood":
            inner = regions["wide"]
            outer = regions["ood"]
            while True:
                x, y = rng.uniform(outer[0], outer[1]), rng.uniform(outer[2], outer[3])
                if not (inner[0] <= x <= inner[1] and inner[2] <= y <= inner[3]):
                    break
        else:
            r = regions[init]
            x, y = rng.uniform(r[0], r[1]), rng.uniform(r[2], r[3])
        yaw = rng.uniform(-_MAX_YAW[init], _MAX_YAW[init]) if _MAX_YAW[init] > 0 else 0.0
        pos = np.array([x * spec.x_sign, y, spec.rest_z[obj]])
        poses[obj] = np.concatenate([pos, yaw_quat(yaw * spec.x_sign)])
    return poses


def arm_start_noise(init: str, rng: np.random.Generator) -> np.ndarray:
    """Joint offsets [2, 6] added to gym-aloha's start pose (zero for `default`)."""
    scale = _ARM_NOISE[check_init(init)]
    return rng.uniform(-scale, scale, size=(2, 6)) if scale > 0 else np.zeros((2, 6))
