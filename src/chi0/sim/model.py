"""gym-aloha's MuJoCo model, loaded and indexed for direct control (no dm_control in the loop).

Why not dm_control: its per-step overhead (observation dicts, three 640×480 renders per
step in gym-aloha's task) is what stands between the physics (≈3000 steps/s here) and the
benchmark's speed targets. We keep gym-aloha's XML, joint layout, actuator gains, 2 ms
physics step and 50 Hz control (10 physics substeps per control step), and drive
`mujoco.MjModel`/`MjData` ourselves.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from chi0.sim.tasks import BIN_CENTER, BIN_FLOOR_T, BIN_HALF, BIN_WALL_H, BIN_WALL_T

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


@functools.cache
def _xml_path(base_task: str) -> str:
    from gym_aloha.constants import ASSETS_DIR

    files = {"transfer_cube": "bimanual_viperx_transfer_cube.xml", "insertion": "bimanual_viperx_insertion.xml",
             "handover_bin": "bimanual_viperx_transfer_cube.xml"}
    return str(ASSETS_DIR / files[base_task])


def load_model(base_task: str, mirrored: bool = False) -> mujoco.MjModel:
    """A fresh MjModel for `base_task` with render settings for speed (no shadows, no MSAA).

    Each environment gets its own copy so perturbations may edit friction per env.
    gym-aloha's XML already has `left_wrist`/`right_wrist` cameras, so no camera is added.
    """
    spec = mujoco.MjSpec.from_file(_xml_path(base_task))
    if base_task == "handover_bin":
        _add_bin_scene(spec, x_sign=-1.0 if mirrored else 1.0)
    for light in spec.lights:
        light.castshadow = False
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    model = spec.compile()
    if model.nmat:
        model.mat_reflectance[:] = 0.0
    if abs(model.opt.timestep - PHYSICS_DT) > 1e-9:
        raise ValueError(f"{_xml_path(base_task)}: physics timestep {model.opt.timestep}, expected {PHYSICS_DT}")
    return model


_CUBE_COLOURS = {"box2": [0.1, 0.3, 1.0, 1.0], "box3": [0.1, 0.8, 0.2, 1.0]}


def _add_bin_scene(spec: mujoco.MjSpec, x_sign: float) -> None:
    """handover_bin: gym-aloha's transfer-cube scene plus two more cubes (same size, mass and contact
    parameters as its red one) and an open bin (floor plate + four walls) on the receiver's side.
    The bin is static, at x_sign × the original task's position (the mirrored task has it at -x)."""
    red = spec.geom("red_box")
    for name, rgba in _CUBE_COLOURS.items():
        body = spec.worldbody.add_body(name=name, pos=[0.0, 0.5, 0.05])
        body.add_freejoint(name=f"{name}_joint")
        body.mass = 0.05
        body.inertia = [0.002, 0.002, 0.002]
        body.ipos = [0.0, 0.0, 0.0]  # (left unset it copies the body position: an off-centre mass)
        body.explicitinertial = True
        body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, 0.02], rgba=rgba,
                      condim=red.condim, solimp=red.solimp, solref=red.solref, friction=red.friction)
    joint = spec.joint("red_box_joint")
    for name in _CUBE_COLOURS:
        spec.joint(f"{name}_joint").frictionloss = joint.frictionloss
    hx, hy = BIN_HALF
    t, h = BIN_WALL_T, BIN_WALL_H
    bin_body = spec.worldbody.add_body(name="bin", pos=[x_sign * BIN_CENTER[0], BIN_CENTER[1], 0.0])
    grey = [0.55, 0.45, 0.35, 1.0]
    parts = {"bin_floor": ([0, 0, BIN_FLOOR_T / 2], [hx + t, hy + t, BIN_FLOOR_T / 2]),
             "bin_wall_xn": ([-hx - t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
             "bin_wall_xp": ([hx + t / 2, 0, h / 2], [t / 2, hy + t, h / 2]),
             "bin_wall_yn": ([0, -hy - t / 2, h / 2], [hx, t / 2, h / 2]),
             "bin_wall_yp": ([0, hy + t / 2, h / 2], [hx, t / 2, h / 2])}
    for name, (pos, size) in parts.items():
        bin_body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, rgba=grey)
    for key in list(spec.keys):  # gym-aloha's keyframe has the one-cube qpos size
        spec.delete(key)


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
