"""Task definitions: names, arm roles, initial-state distributions, milestones, stages, success.

A mirrored task is the same task reflected through the plane x = 0: objects are sampled at
mirrored x and the arms swap roles (in `transfer_cube` the right arm picks and hands over to
the left; in `transfer_cube_mirrored` the left arm picks). The model, cameras and joint
layout are unchanged, so a mirrored episode is a plain episode of the mirrored task.

Stages (ground truth for Stage Advantage):
- transfer_cube: 0 pick (reach, grasp, lift), 1 hand over (meet, receiver grasps, picker releases).
- insertion: 0 grasp (both arms reach and grasp), 1 lift-and-align (both lifted, peg brought in
  line with the socket), 2 insert (peg pushed along the socket axis onto the pin).
- towel_fold (garment, MuJoCo flexcomp; chi0.sim.towel): 0 grasp two adjacent corners (one per
  arm), 1 lift and spread the towel, 2 fold it in half onto the far edge, 3 release and smooth.
  The mirrored task places the towel at mirrored x (right of centre -> left of centre).
- handover_bin (long horizon): three cubes, each picked by the picker, handed over, and dropped by
  the receiver into a bin on its side. Per cube k (0, 1, 2): stage 2k pick and hand over, stage
  2k+1 carry to the bin and release (6 stages).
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
# handover_bin's bin (receiver side, ORIGINAL frame: x < 0): inner half sizes, wall height/thickness
BIN_CENTER = np.array([-0.19, 0.5])
BIN_HALF = np.array([0.075, 0.12])
BIN_WALL_H = 0.04
BIN_WALL_T = 0.008
BIN_FLOOR_T = 0.004
BIN_CUBES = ("box", "box2", "box3")  # in the order the expert bins them

INITS = ("default", "wide", "ood")


@dataclass(frozen=True)
class TaskSpec:
    name: str
    base: str  # "transfer_cube" | "insertion" | "handover_bin"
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
# per cube k = 1..3 (counted in binning order): the picker grasps it, hands it over, it lies in the bin
_BIN_MILESTONES = {"grasp_1": 10, "handover_1": 10, "binned_1": 13, "grasp_2": 10, "handover_2": 10,
                   "binned_2": 13, "grasp_3": 10, "handover_3": 10, "binned_3": 14}


# towel_fold: both near corners pinned, lifted and spread, laid on the far corners, released and settled
_TOWEL_MILESTONES = {"grasp": 25, "lift": 20, "fold": 30, "release": 25}


def _spec(name: str) -> TaskSpec:
    mirrored = name.endswith("_mirrored")
    base = name.removesuffix("_mirrored")
    a, b = ("right", "left") if not mirrored else ("left", "right")
    if base == "towel_fold":  # no rigid objects: the towel's descriptor is the environment state
        return TaskSpec(name, base, mirrored, (), {"left_corner": "left", "right_corner": "right"},
                        dict(_TOWEL_MILESTONES), 4, 1750, (330, 235, 355, 50))
    if base == "transfer_cube":
        return TaskSpec(name, base, mirrored, ("box",), {"picker": a, "receiver": b},
                        dict(_TRANSFER_MILESTONES), 2, 400, (60, 90))
    if base == "handover_bin":
        return TaskSpec(name, base, mirrored, BIN_CUBES, {"picker": a, "receiver": b},
                        dict(_BIN_MILESTONES), 6, 1500, (150, 160, 250, 160, 250, 160))
    return TaskSpec(name, base, mirrored, ("peg", "socket"), {"peg": a, "socket": b},
                    dict(_INSERTION_MILESTONES), 3, 500, (80, 60, 50))


# The language instruction recorded as each frame's `task` (LeRobot) and given to policies.
TASK_PROMPTS: dict[str, str] = {
    "transfer_cube": "Pick up the cube with the right arm and hand it over to the left arm.",
    "transfer_cube_mirrored": "Pick up the cube with the left arm and hand it over to the right arm.",
    "insertion": "Grasp the peg with the right arm and the socket with the left arm, then insert the peg.",
    "insertion_mirrored": "Grasp the peg with the left arm and the socket with the right arm, then insert the peg.",
    "handover_bin": "Pick up each cube with the right arm, hand it over to the left arm, and drop it in the bin.",
    "handover_bin_mirrored": "Pick up each cube with the left arm, hand it over to the right arm, and drop it in the bin.",
    "towel_fold": "Grasp the two near corners of the towel, lift and spread it, fold it in half onto the far edge, "
                  "and release it.",
    "towel_fold_mirrored": "Grasp the two near corners of the towel, lift and spread it, fold it in half onto the far "
                           "edge, and release it.",
}

TASKS: tuple[str, ...] = ("transfer_cube", "insertion", "transfer_cube_mirrored", "insertion_mirrored",
                          "handover_bin", "handover_bin_mirrored", "towel_fold", "towel_fold_mirrored")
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
    # three cubes in a triangle >= 10 cm apart; the one nearest the picker is binned first
    "handover_bin": {"box": {"default": (0.15, 0.21, 0.47, 0.53), "wide": (0.13, 0.23, 0.45, 0.55),
                             "ood": (0.11, 0.25, 0.43, 0.57)},
                     "box2": {"default": (0.02, 0.08, 0.36, 0.42), "wide": (0.0, 0.1, 0.34, 0.44),
                              "ood": (-0.02, 0.12, 0.32, 0.46)},
                     "box3": {"default": (0.02, 0.08, 0.58, 0.64), "wide": (0.0, 0.1, 0.56, 0.66),
                              "ood": (-0.02, 0.12, 0.54, 0.68)}},
}
MIN_OBJECT_GAP = 0.08  # centres of sampled objects at least this far apart (resampled otherwise)
_MAX_YAW = {"default": 0.0, "wide": np.deg2rad(20), "ood": np.deg2rad(35)}
_ARM_NOISE = {"default": 0.0, "wide": 0.04, "ood": 0.1}
_REST_Z = {"box": CUBE_REST_Z, "box2": CUBE_REST_Z, "box3": CUBE_REST_Z, "peg": PEG_REST_Z,
           "socket": SOCKET_REST_Z}
REST_Z = _REST_Z


def sample_object_poses(spec: TaskSpec, init: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Object poses (pos + wxyz quat) from the task's `init` distribution.

    `default` is gym-aloha's distribution (uniform box, no yaw). `wide` enlarges the box and
    adds yaw. `ood` samples only OUTSIDE the wide box (a ring around it) with larger yaw, so
    its support is disjoint from what default/wide demonstrations cover.
    """
    check_init(init)
    for _ in range(100):
        poses = _sample_once(spec, init, rng)
        xy = np.array([p[:2] for p in poses.values()])
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
        if gaps.min() >= MIN_OBJECT_GAP or spec.base != "handover_bin":
            return poses
    raise RuntimeError(f"{spec.name}: could not place the objects {MIN_OBJECT_GAP} m apart")


def _sample_once(spec: TaskSpec, init: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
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
