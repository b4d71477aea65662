"""Damped-least-squares differential inverse kinematics on the MuJoCo model.

The expert plans tool-centre-point (TCP) poses; this turns a pose into 6 joint targets for
one arm. It works on a scratch `MjData` so the simulation state is never touched.
"""

from __future__ import annotations

import mujoco
import numpy as np

from chi0.sim.model import TCP_OFFSET, ArmIndex


def rot_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) that takes `current` to `target` (3×3 matrices)."""
    q_t = np.empty(4)
    q_c = np.empty(4)
    mujoco.mju_mat2Quat(q_t, target.reshape(-1))
    mujoco.mju_mat2Quat(q_c, current.reshape(-1))
    err = np.empty(3)
    # mju_subQuat gives the rotation from q_c to q_t in q_c's frame; rotate to world.
    mujoco.mju_subQuat(err, q_t, q_c)
    return current @ err


class ArmIK:
    """Solve TCP pose -> arm joint targets for one arm."""

    def __init__(self, model: mujoco.MjModel, arm: ArmIndex, *, damping: float = 0.03,
                 rot_weight: float = 0.3, iterations: int = 4, max_step: float = 0.15,
                 posture_weight: float = 0.05) -> None:
        self.model = model
        self.arm = arm
        self.data = mujoco.MjData(model)
        self.damping = damping
        self.rot_weight = rot_weight
        self.iterations = iterations
        self.max_step = max_step
        self.posture_weight = posture_weight
        self._posture_sel = np.zeros((2, 6))
        self._posture_sel[0, 3] = self._posture_sel[1, 5] = 1.0
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and gripper rotation for arm joints `q` (other joints at zero)."""
        d = self.data
        d.qpos[self.arm.qpos] = q
        mujoco.mj_kinematics(self.model, d)
        rot = d.xmat[self.arm.gripper_body].reshape(3, 3)
        return d.xpos[self.arm.gripper_body] + rot @ TCP_OFFSET, rot.copy()

    def solve(self, q_seed: np.ndarray, pos: np.ndarray, rot: np.ndarray | None) -> np.ndarray:
        """Joint targets near `q_seed` whose TCP reaches `pos` (and `rot` unless None)."""
        m, d, arm = self.model, self.data, self.arm
        q = np.array(q_seed, dtype=np.float64)
        lo, hi = arm.jnt_range[:, 0], arm.jnt_range[:, 1]
        for _ in range(self.iterations):
            d.qpos[arm.qpos] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            body_rot = d.xmat[arm.gripper_body].reshape(3, 3)
            tcp = d.xpos[arm.gripper_body] + body_rot @ TCP_OFFSET
            mujoco.mj_jac(m, d, self._jacp, self._jacr, tcp, arm.gripper_body)
            jp = self._jacp[:, arm.dof]
            e_pos = pos - tcp
            if rot is None:
                jac, err = jp, e_pos
            else:
                jr = self._jacr[:, arm.dof] * self.rot_weight
                jac = np.vstack([jp, jr])
                err = np.concatenate([e_pos, rot_error(rot, body_rot) * self.rot_weight])
            # Soft posture rows keep forearm roll and wrist rotate near zero: without them the
            # solver may wander into the equivalent flipped-wrist branch and end at joint limits.
            jac = np.vstack([jac, self._posture_sel * self.posture_weight])
            err = np.concatenate([err, -self.posture_weight * (self._posture_sel @ q)])
            jjt = jac @ jac.T + (self.damping**2) * np.eye(jac.shape[0])
            dq = jac.T @ np.linalg.solve(jjt, err)
            norm = np.abs(dq).max()
            if norm > self.max_step:
                dq *= self.max_step / norm
            q = np.clip(q + dq, lo, hi)
            if np.linalg.norm(e_pos) < 2e-4 and (rot is None or np.linalg.norm(err[3:]) < 2e-3):
                break
        return q
