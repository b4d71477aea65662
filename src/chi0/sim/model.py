"""gym-aloha's MuJoCo model, loaded and indexed for direct control (no dm_control in the loop).

Why not dm_control: its per-step overhead (observation dicts, three 640×480 renders per
step in gym-aloha's task) is what stands between the physics (≈3000 steps/s here) and the
benchmark's speed targets. We keep gym-aloha's XML, joint layout, actuator gains, 2 ms
physics step and 50 Hz control (10 physics substeps per control step), and drive
`mujoco.MjModel`/`MjData` ourselves.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

CONTROL_HZ = 50
PHYSICS_DT = 0.002
N_SUBSTEPS = 10  # 50 Hz control over a 2 ms physics step, as dm_control computes for gym-aloha
ARM_SIDES = ("left", "right")

# gym-aloha's puppet gripper normalisation (gym_aloha.constants); 0 = closed, 1 = open.
GRIPPER_POS_OPEN = 0.05800
GRIPPER_POS_CLOSE = 0.01844

# Tool centre point between the finger pads, in the gripper_link frame (x points along the fingers).
# The finger pads span local x 0.064..0.154 (measured from the meshes); 0.13 grasps near the tips.
TCP_OFFSET = np.array([0.13, 0.0, 0.0])

START_ARM_QPOS = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
START_FINGER = 0.02239

ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")


def normalize_gripper(finger_qpos: np.ndarray | float) -> np.ndarray | float:
    return (finger_qpos - GRIPPER_POS_CLOSE) / (GRIPPER_POS_OPEN - GRIPPER_POS_CLOSE)


def unnormalize_gripper(g: np.ndarray | float) -> np.ndarray | float:
    return g * (GRIPPER_POS_OPEN - GRIPPER_POS_CLOSE) + GRIPPER_POS_CLOSE


@dataclass(frozen=True)
class ArmIndex:
    """Addresses of one arm in qpos/qvel/ctrl and its end-effector body."""

    side: str
    qpos: np.ndarray  # 6 arm joints
    dof: np.ndarray
    finger_qpos: tuple[int, int]  # left_finger, right_finger (right = -left)
    ctrl: np.ndarray  # 8 actuators: 6 arm joints, 2 fingers
    gripper_body: int
    base_body: int
    finger_geoms: tuple[int, int]
    geoms: np.ndarray  # every geom of the arm (for contacts with the table etc.)
    jnt_range: np.ndarray  # [6, 2]


@dataclass(frozen=True)
class ObjectIndex:
    name: str
    body: int
    qpos: int  # free joint qpos address (7)
    dof: int  # free joint dof address (6)
    geoms: np.ndarray


ASSET_FILES = {"transfer_cube": "bimanual_viperx_transfer_cube.xml", "insertion": "bimanual_viperx_insertion.xml"}
"""gym-aloha's two scenes; a family builds on one of them (chi0.sim.tasks)."""


@functools.cache
def aloha_xml(scene: str) -> str:
    """Path of gym-aloha's XML for `scene` ("transfer_cube" or "insertion")."""
    from gym_aloha.constants import ASSETS_DIR

    if scene not in ASSET_FILES:
        raise KeyError(f"unknown gym-aloha scene {scene!r}; expected one of {', '.join(ASSET_FILES)}")
    return str(ASSETS_DIR / ASSET_FILES[scene])


def load_model(scene: str, edit: Callable[[mujoco.MjSpec], None] | None = None) -> mujoco.MjModel:
    """A fresh MjModel of gym-aloha's `scene` with render settings for speed (no shadows, no MSAA).

    `edit` changes the scene first (a family's extra bodies, e.g. handover_bin's cubes and bin).
    Each environment gets its own copy so perturbations may edit friction per env.
    gym-aloha's XML already has `left_wrist`/`right_wrist` cameras, so no camera is added.
    """
    spec = mujoco.MjSpec.from_file(aloha_xml(scene))
    if edit is not None:
        edit(spec)
    for light in spec.lights:
        light.castshadow = False
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    model = spec.compile()
    if model.nmat:
        model.mat_reflectance[:] = 0.0
    if abs(model.opt.timestep - PHYSICS_DT) > 1e-9:
        raise ValueError(f"{aloha_xml(scene)}: physics timestep {model.opt.timestep}, expected {PHYSICS_DT}")
    return model


def arm_index(model: mujoco.MjModel, side: str) -> ArmIndex:
    prefix = f"vx300s_{side}/"
    jids = [model.joint(prefix + j).id for j in ARM_JOINTS]
    lf, rf = model.joint(prefix + "left_finger").id, model.joint(prefix + "right_finger").id
    ctrl = []
    for jid in [*jids, lf, rf]:
        acts = np.nonzero(model.actuator_trnid[:, 0] == jid)[0]
        if len(acts) != 1:
            raise ValueError(f"gym-aloha model: expected one actuator on joint {model.joint(jid).name}")
        ctrl.append(int(acts[0]))
    base = model.body(f"vx300s_{side}").id
    geoms = [g for g in range(model.ngeom) if _is_descendant(model, int(model.geom_bodyid[g]), base)]
    return ArmIndex(
        side=side,
        qpos=np.array([model.jnt_qposadr[j] for j in jids]),
        dof=np.array([model.jnt_dofadr[j] for j in jids]),
        finger_qpos=(int(model.jnt_qposadr[lf]), int(model.jnt_qposadr[rf])),
        ctrl=np.array(ctrl),
        gripper_body=model.body(prefix + "gripper_link").id,
        base_body=base,
        finger_geoms=(model.geom(prefix + "10_left_gripper_finger").id,
                      model.geom(prefix + "10_right_gripper_finger").id),
        geoms=np.array(geoms),
        jnt_range=np.array([model.jnt_range[j] for j in jids]),
    )


def object_index(model: mujoco.MjModel, body_name: str) -> ObjectIndex:
    body = model.body(body_name).id
    jnt = int(model.body_jntadr[body])
    geoms = np.nonzero(model.geom_bodyid == body)[0]
    return ObjectIndex(name=body_name, body=body, qpos=int(model.jnt_qposadr[jnt]),
                       dof=int(model.jnt_dofadr[jnt]), geoms=geoms)


def _is_descendant(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return False


def tcp_pose(data: mujoco.MjData, arm: ArmIndex) -> tuple[np.ndarray, np.ndarray]:
    """World position of the tool centre point and the gripper_link rotation matrix."""
    rot = data.xmat[arm.gripper_body].reshape(3, 3)
    return data.xpos[arm.gripper_body] + rot @ TCP_OFFSET, rot.copy()
