"""Task definitions: names, arm roles, initial-state distributions, milestones, stages, success.

A mirrored task is the same task reflected through the plane x = 0: objects are sampled at
mirrored x and the arms swap roles (in `transfer_cube` the right arm picks and hands over to
the left; in `transfer_cube_mirrored` the left arm picks). The model, cameras and joint
layout are unchanged, so a mirrored episode is a plain episode of the mirrored task.

Stages (ground truth for Stage Advantage):
- transfer_cube: 0 pick (reach, grasp, lift), 1 hand over (meet, receiver grasps, picker releases).
- insertion: 0 grasp (both arms reach and grasp), 1 lift-and-align (both lifted, peg brought in
  line with the socket), 2 insert (peg pushed along the socket axis onto the pin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TABLE_Z = 0.0
CUBE_HALF = 0.02
PEG_HALF = np.array([0.06, 0.01, 0.01])
SOCKET_REST_Z = 0.022  # the socket's bottom plate is 0.022 below its body origin
PEG_REST_Z = 0.01
CUBE_REST_Z = 0.02
LIFT_MARGIN = 0.02  # an object counts as lifted when this far above its resting height

INITS = ("default", "wide", "ood")


@dataclass(frozen=True)
class TaskSpec:
    name: str
    base: str  # "transfer_cube" | "insertion"
    mirrored: bool
    objects: tuple[str, ...]  # body names, in environment_state order
    roles: dict[str, str]  # role -> arm side
    milestones: dict[str, int]  # ordered name -> credit, sums to 100
    num_stages: int
    max_steps: int
    nominal_stage_steps: tuple[int, ...]  # typical expert steps per stage, for online progress

    @property
    def x_sign(self) -> float:
        """+1 for the original task (picker / peg arm on the right, x > 0), -1 mirrored."""
        return -1.0 if self.mirrored else 1.0


_TRANSFER_MILESTONES = {"grasp": 20, "lift": 20, "handover": 30, "release": 30}
_INSERTION_MILESTONES = {"grasp_peg": 15, "grasp_socket": 15, "lift": 20, "align": 20, "insert": 30}


def _spec(name: str) -> TaskSpec:
    mirrored = name.endswith("_mirrored")
    base = name.removesuffix("_mirrored")
    a, b = ("right", "left") if not mirrored else ("left", "right")
    if base == "transfer_cube":
        return TaskSpec(name, base, mirrored, ("box",), {"picker": a, "receiver": b},
                        dict(_TRANSFER_MILESTONES), 2, 400, (60, 90))
    return TaskSpec(name, base, mirrored, ("peg", "socket"), {"peg": a, "socket": b},
                    dict(_INSERTION_MILESTONES), 3, 500, (80, 60, 50))


# The language instruction recorded as each frame's `task` (LeRobot) and given to policies.
TASK_PROMPTS: dict[str, str] = {
    "transfer_cube": "Pick up the cube with the right arm and hand it over to the left arm.",
    "transfer_cube_mirrored": "Pick up the cube with the left arm and hand it over to the right arm.",
    "insertion": "Grasp the peg with the right arm and the socket with the left arm, then insert the peg.",
    "insertion_mirrored": "Grasp the peg with the left arm and the socket with the right arm, then insert the peg.",
}

TASKS: tuple[str, ...] = ("transfer_cube", "insertion", "transfer_cube_mirrored", "insertion_mirrored")
TASK_SPECS: dict[str, TaskSpec] = {t: _spec(t) for t in TASKS}
MILESTONES: dict[str, dict[str, int]] = {t: s.milestones for t, s in TASK_SPECS.items()}
NUM_STAGES: dict[str, int] = {t: s.num_stages for t, s in TASK_SPECS.items()}


def get_task(task: str) -> TaskSpec:
    if task not in TASK_SPECS:
        raise KeyError(f"unknown sim task {task!r}; expected one of {', '.join(TASKS)}")
    return TASK_SPECS[task]


def check_init(init: str) -> str:
    if init not in INITS:
        raise ValueError(f"unknown init distribution {init!r}; expected one of {', '.join(INITS)}")
    return init


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


# Regions in the ORIGINAL (unmirrored) frame: (x_lo, x_hi, y_lo, y_hi).
_REGIONS = {
    "transfer_cube": {"box": {"default": (0.0, 0.2, 0.4, 0.6), "wide": (-0.04, 0.24, 0.36, 0.64),
                              "ood": (-0.07, 0.27, 0.33, 0.67)}},
    "insertion": {"peg": {"default": (0.1, 0.2, 0.4, 0.6), "wide": (0.07, 0.23, 0.37, 0.63),
                          "ood": (0.05, 0.25, 0.34, 0.66)},
                  "socket": {"default": (-0.2, -0.1, 0.4, 0.6), "wide": (-0.23, -0.07, 0.37, 0.63),
                             "ood": (-0.25, -0.05, 0.34, 0.66)}},
}
_MAX_YAW = {"default": 0.0, "wide": np.deg2rad(20), "ood": np.deg2rad(35)}
_ARM_NOISE = {"default": 0.0, "wide": 0.04, "ood": 0.1}
_REST_Z = {"box": CUBE_REST_Z, "peg": PEG_REST_Z, "socket": SOCKET_REST_Z}


def sample_object_poses(spec: TaskSpec, init: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Object poses (pos + wxyz quat) from the task's `init` distribution.

    `default` is gym-aloha's distribution (uniform box, no yaw). `wide` enlarges the box and
    adds yaw. `ood` samples only OUTSIDE the wide box (a ring around it) with larger yaw, so
    its support is disjoint from what default/wide demonstrations cover.
    """
    check_init(init)
    poses = {}
    for obj, regions in _REGIONS[spec.base].items():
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
        pos = np.array([x * spec.x_sign, y, _REST_Z[obj]])
        poses[obj] = np.concatenate([pos, yaw_quat(yaw * spec.x_sign)])
    return poses


def arm_start_noise(init: str, rng: np.random.Generator) -> np.ndarray:
    """Joint offsets [2, 6] added to gym-aloha's start pose (zero for `default`)."""
    scale = _ARM_NOISE[check_init(init)]
    return rng.uniform(-scale, scale, size=(2, 6)) if scale > 0 else np.zeros((2, 6))
