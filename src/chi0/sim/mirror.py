"""Mirror kinematics of the ALOHA model: the per-joint sign map and episode mirroring.

The array maths (swap the arm blocks and apply signs, reflect object poses) is the data layer's
(`chi0.data.augment`), shared with `chi0 augment mirror`; this module adds what only the
simulator knows: the sign map measured on the MuJoCo model and the physics-state layout. How a
task's objects mirror (rigid poses, or the towel's descriptor and vertices) is its family's
`TaskFamily.mirror` (chi0.sim.tasks), looked up by task name.

Mirroring an episode through the plane x = 0 swaps the arms, and each swapped joint value
must be multiplied by the sign with which that joint maps onto its mirror image (a reflection
turns a rotation by θ about an axis into a rotation by −θ about the reflected axis, so joints
about axes parallel to the mirror plane's normal keep their sign and the others flip).
`aloha_mirror_sign_map` measures this on the MuJoCo model instead of assuming it: perturb one
joint of the left arm, reflect the resulting gripper frame, and keep the sign on the right arm
that reproduces it.

The reference release mirrors by swapping the arm blocks only (no signs); chi0 applies the
signs, and the test suite checks that only the signed mirror replays to success.

The same reflection in rotation space, `mirror_rot` (chi0.sim.expert, re-exported here), turns the
scripted experts' fixed orientation targets into the mirrored task's, so a `_mirrored` task's expert
does what the mirror of the original's demonstration shows (tests/sim/test_mirrored_expert.py).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from chi0.data.augment import mirror_arms
from chi0.keys import ACTION_KEY, ENV_KEY, STATE_KEY
from chi0.sim.expert import MIRROR_X, mirror_rot
from chi0.sim.model import START_ARM_QPOS, arm_index, load_model
from chi0.sim.tasks import get_family, mirrored_task

__all__ = ["aloha_mirror_sign_map", "mirror_episode", "mirror_physics_state", "mirror_rot", "mirror_sim_info",
           "mirrored_task"]

# Points of the gripper frame in the arm's plane of symmetry (local x-z; chi0.sim.expert.GRIPPER_LATERAL_FLIP
# reverses the normal to it), and the reflection through x = 0 that the expert's `mirror_rot` shares.
_PROBE_LOCAL = np.array([[0.0, 0.0, 0.0], [0.13, 0.0, 0.0], [0.1, 0.0, 0.05]])
_REFLECT = MIRROR_X


def _probe_points(model: mujoco.MjModel, data: mujoco.MjData, side: str, q: np.ndarray) -> np.ndarray:
    arm = arm_index(model, side)
    data.qpos[arm.qpos] = q
    mujoco.mj_kinematics(model, data)
    rot = data.xmat[arm.gripper_body].reshape(3, 3)
    return data.xpos[arm.gripper_body] + _PROBE_LOCAL @ rot.T


@functools.cache
def _sign_map_cached() -> tuple[float, ...]:
    model = load_model("transfer_cube")
    data = mujoco.MjData(model)
    arm_signs = []
    for j in range(6):
        delta = np.zeros(6)
        delta[j] = 0.3
        left = _probe_points(model, data, "left", START_ARM_QPOS + delta) @ _REFLECT.T
        errs = {}
        for sign in (1.0, -1.0):
            right = _probe_points(model, data, "right", START_ARM_QPOS + sign * delta)
            errs[sign] = float(np.abs(right - left).max())
        best = min(errs, key=errs.get)
        if errs[best] > 1e-3:
            raise RuntimeError(f"mirror sign map: joint {j} has no mirror image (errors {errs})")
        arm_signs.append(best)
    arm_signs.append(1.0)  # the normalised gripper opening is the same on both sides
    return tuple(arm_signs + arm_signs)


def aloha_mirror_sign_map() -> np.ndarray:
    """14 signs in the action layout: mirrored[left] = signs[:7] * original[right], and vice versa."""
    return np.array(_sign_map_cached(), dtype=np.float32)


def environment_state_mirror(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """The mirror of `task`'s observation.environment_state rows (rigid poses, or the towel's cloth
    descriptor), for `MirrorConfig(environment_state="custom", environment_state_mirror=...)`."""
    return get_family(task).mirror.environment_state


def mirror_physics_state(state: dict[str, Any], task: str, signs: np.ndarray | None = None
                         ) -> dict[str, np.ndarray]:
    """Mirror a recorded `{qpos, qvel, ctrl}` of `task`'s model (layout: left 8, right 8, objects);
    the objects' part mirrors as the task's family says (free-joint poses, towel vertex slides)."""
    objects = get_family(task).mirror
    s = aloha_mirror_sign_map() if signs is None else np.asarray(signs, dtype=np.float64)
    qpos = np.asarray(state["qpos"], dtype=np.float64)
    qvel = np.asarray(state["qvel"], dtype=np.float64)
    ctrl = np.asarray(state["ctrl"], dtype=np.float64)
    out_q = np.r_[_mirror_arm(qpos[8:16], s), _mirror_arm(qpos[:8], s), objects.object_qpos(qpos[16:])]
    out_v = np.r_[_mirror_arm(qvel[8:16], s), _mirror_arm(qvel[:8], s), objects.object_qvel(qvel[16:])]
    out_c = np.r_[_mirror_arm(ctrl[8:16], s), _mirror_arm(ctrl[:8], s)]
    return {"qpos": out_q, "qvel": out_v, "ctrl": out_c}


def _mirror_arm(block: np.ndarray, signs: np.ndarray) -> np.ndarray:
    """One arm's 8 physics values (6 joints, then the left and right finger slides) as the other arm's.

    The fingers slide along the gripper's local y, which the reflection reverses: the left finger's
    image is the other arm's right finger, at the negated slide, so (f_left, f_right) -> (-f_right,
    -f_left). A symmetric opening (f_right = -f_left) is unchanged; a grip around an off-centre object
    would otherwise come out mirrored by up to the finger travel."""
    return np.r_[block[:6] * signs[:6], -block[7], -block[6]]


def mirror_episode(episode: dict[str, Any], task: str, signs: np.ndarray | None = None) -> dict[str, Any]:
    """Mirror the arrays of one episode of `task` (any of `observation.state`, `action`,
    `observation.environment_state`, `initial_state`); other keys are copied unchanged. The result
    is an episode of `mirrored_task(task)`.

    `signs=np.ones(14)` gives the reference's swap-only mirror (for comparison).
    """
    family = get_family(task)
    out = dict(episode)
    arm_signs = aloha_mirror_sign_map() if signs is None else np.asarray(signs, dtype=np.float32)
    for key in (STATE_KEY, ACTION_KEY):
        if key in episode:
            out[key] = mirror_arms(np.asarray(episode[key]), arm_signs)
    if ENV_KEY in episode:
        out[ENV_KEY] = family.mirror.environment_state(np.asarray(episode[ENV_KEY]))
    if "initial_state" in episode and episode["initial_state"] is not None:
        out["initial_state"] = mirror_physics_state(episode["initial_state"], task, signs)
    return out


SIM_STATE_INFO = {"qpos": "sim_initial_qpos", "qvel": "sim_initial_qvel", "ctrl": "sim_initial_ctrl"}


def mirror_sim_info(info: dict[str, Any], signs: np.ndarray | None = None) -> dict[str, Any]:
    """The simulator metadata of a mirrored episode, from its source episode's (`chi0 sim collect` fields):
    `sim_task` → its mirrored task, `sim_initial_qpos/qvel/ctrl` → the mirrored physics state (the warm-start
    accelerations are not mirrored: dropped, the solver starts cold). Empty for non-simulator episodes, so
    the mirrored-replay check of docs/augment.md can be run on mirrored data."""
    if not info.get("sim_task") or any(info.get(k) is None for k in SIM_STATE_INFO.values()):
        return {}
    state = {k: np.asarray(info[v], dtype=np.float64) for k, v in SIM_STATE_INFO.items()}
    task = str(info["sim_task"])
    mirrored = mirror_physics_state(state, task, None if signs is None else np.asarray(signs, dtype=np.float64))
    out: dict[str, Any] = {"sim_task": mirrored_task(task)}
    out.update({SIM_STATE_INFO[k]: v.tolist() for k, v in mirrored.items()})
    for key in ("sim_init", "seed"):
        if info.get(key) is not None:
            out[key] = info[key]
    return out
