"""The base gymnasium environment: gym-aloha's MuJoCo model driven directly at 50 Hz.

Each task family (chi0.sim.tasks) subclasses `AlohaSimEnv` for its scene; `chi0.sim.make_env`
looks the family up and builds its env class.

Action: 14 absolute joint targets `[left 6, left gripper, right 6, right gripper]`, grippers
normalised (0 closed, 1 open) as in gym-aloha. Observation: LeRobot keys
(`observation.state`, `observation.environment_state`, `observation.images.<cam>`).
"""

from __future__ import annotations

import atexit
import weakref
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from chi0.keys import ENV_KEY, STATE_KEY, camera_key
from chi0.sim.family import TaskFamily
from chi0.sim.model import (
    ARM_SIDES,
    N_SUBSTEPS,
    START_ARM_QPOS,
    START_FINGER,
    arm_index,
    load_model,
    normalize_gripper,
    object_index,
    unnormalize_gripper,
)
from chi0.sim.perturb import Perturbations, as_perturbations
from chi0.sim.scoring import Facts, SceneReader, Tracker
from chi0.sim.spec import TaskSpec, arm_start_noise, check_init, sample_object_poses
from chi0.utils.gl import ensure_headless_gl

_LIVE_ENVS: weakref.WeakSet[AlohaSimEnv] = weakref.WeakSet()
_CLOSE_REGISTERED = False


def _close_renderers() -> None:
    """Free GL contexts at exit, before MuJoCo's own eglTerminate handler (registered when the
    first context was made, so it runs after this one) — freeing them later raises EGL errors."""
    for env in list(_LIVE_ENVS):
        env.close()


CAMERAS = ("top", "left_wrist", "right_wrist", "angle", "front_close", "left_pillar", "right_pillar")
ACTION_DIM = 14
OUT_OF_RANGE = ("error", "clip")


UNSTABLE = "simulation_unstable"
_BADQACC, _BADQVEL, _BADQPOS = (int(mujoco.mjtWarning.mjWARN_BADQACC), int(mujoco.mjtWarning.mjWARN_BADQVEL),
                                int(mujoco.mjtWarning.mjWARN_BADQPOS))


def unstable_warnings(data: mujoco.MjData) -> int:
    """How often MuJoCo has found NaN, Inf or huge values in this state (each time it resets the state).
    Read twice per control step, so one view of the counters (~2 µs) rather than a struct per warning (~5 µs)."""
    n = data.warning.number
    return int(n[_BADQACC] + n[_BADQVEL] + n[_BADQPOS])


class AlohaSimEnv(gym.Env):
    """One ALOHA task of rigid objects. See `chi0.sim.make_env` for the arguments; `family` is the
    task's registry entry (chi0.sim.tasks), which make_env passes.

    A family's subclass names its gym-aloha `scene` and its `reader_class` (the scene facts), and may
    edit the scene (`_load_model`) or replace the whole of `_build_scene` (a deformable task)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}
    scene: ClassVar[str] = ""  # gym-aloha's XML (chi0.sim.model.ASSET_FILES); set by each family's env
    reader_class: ClassVar[type[SceneReader]] = SceneReader

    def __init__(self, task: str, *, family: TaskFamily, obs: str = "state", init: str = "default",
                 perturbations: Perturbations | dict[str, Any] | None = None, seed: int | None = None,
                 image_size: tuple[int, int] = (96, 128), cameras: tuple[str, ...] | list[str] = ("top",),
                 max_steps: int | None = None, out_of_range: str = "error", privileged: bool = False) -> None:
        super().__init__()
        self.family = family
        self.spec_task: TaskSpec = family.spec(task)
        if obs not in ("state", "pixels"):
            raise ValueError(f"obs={obs!r}: expected 'state' or 'pixels'")
        if out_of_range not in OUT_OF_RANGE:
            raise ValueError(f"out_of_range={out_of_range!r}: expected one of {OUT_OF_RANGE}")
        self.task = task
        self.obs_mode = obs
        self.privileged = bool(privileged)
        # Pixel observations are honest by default: cameras, joints (and the prompt) only. Simulator
        # state (object poses) is the low-dimensional state mode's observation, or an explicit opt-in.
        self.exposes_environment_state = obs == "state" or self.privileged
        self.init = check_init(init)
        self.perturbations = as_perturbations(perturbations)
        family.check_perturbations(self.perturbations)
        self.out_of_range = out_of_range
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.cameras = tuple(cameras)
        for cam in self.cameras:
            if cam not in CAMERAS:
                raise ValueError(f"unknown camera {cam!r}; expected some of {CAMERAS}")
        if obs == "pixels" and not self.cameras:
            raise ValueError("obs='pixels' needs at least one camera")
        self.max_steps = int(max_steps) if max_steps is not None else self.spec_task.max_steps
        if self.max_steps < 1:
            raise ValueError(f"max_steps={self.max_steps}: expected >= 1")
        self.render_mode = "rgb_array"

        self._build_scene()
        self._base_friction = self.model.geom_friction.copy()
        self._base_priority = self.model.geom_priority.copy()
        self._renderer: mujoco.Renderer | None = None

        lo = np.concatenate([np.r_[self.arms[s].jnt_range[:, 0], 0.0] for s in ARM_SIDES]).astype(np.float32)
        hi = np.concatenate([np.r_[self.arms[s].jnt_range[:, 1], 1.0] for s in ARM_SIDES]).astype(np.float32)
        self.action_space = spaces.Box(lo, hi, dtype=np.float32)
        env_dim = self.environment_state_dim()
        obs_spaces: dict[str, spaces.Space] = {
            STATE_KEY: spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float32)}
        if self.exposes_environment_state:
            obs_spaces[ENV_KEY] = spaces.Box(-np.inf, np.inf, (env_dim,), np.float32)
        if obs == "pixels":
            h, w = self.image_size
            for cam in self.cameras:
                obs_spaces[camera_key(cam)] = spaces.Box(0, 255, (h, w, 3), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)

        self._rng = np.random.default_rng(seed)
        self._perturb_rng = _perturbation_stream(seed, self._rng)
        self._seed = seed
        self.step_count = 0
        self.tracker = self._new_tracker()
        self.facts: Facts | None = None
        self._slip_left = 0
        self._done_success = False
        self.diverged = False  # MuJoCo found NaN/Inf/huge values this episode and reset the state
        self.last_action = np.zeros(ACTION_DIM, dtype=np.float32)
        self.episode_seed: int | None = None

    def _build_scene(self) -> None:
        """Model, data, arm and object indices and the scene reader (a deformable task builds its own)."""
        self.model = self._load_model()
        self.data = mujoco.MjData(self.model)
        self.arms = {side: arm_index(self.model, side) for side in ARM_SIDES}
        self.objects = {name: object_index(self.model, name) for name in self.spec_task.objects}
        self.reader = self.reader_class(self.model, self.spec_task, self.arms, self.objects)

    def _load_model(self) -> mujoco.MjModel:
        if not self.scene:
            raise TypeError(f"{type(self).__name__}: a family's env class names its gym-aloha `scene`")
        return load_model(self.scene)

    def _new_tracker(self) -> Tracker:
        return Tracker(self.spec_task, self.family.rubric)

    def environment_state_dim(self) -> int:
        return 7 * len(self.spec_task.objects)

    # ----------------------------------------------------------------- state
    @property
    def np_random_generator(self) -> np.random.Generator:
        return self._rng

    def get_state(self) -> dict[str, np.ndarray]:
        """Physics state (qpos, qvel, ctrl, qacc_warmstart); `set_state` restores it exactly."""
        return {"qpos": self.data.qpos.copy(), "qvel": self.data.qvel.copy(), "ctrl": self.data.ctrl.copy(),
                "qacc_warmstart": self.data.qacc_warmstart.copy()}

    def set_state(self, state: dict[str, Any]) -> None:
        for key, size in (("qpos", self.model.nq), ("qvel", self.model.nv), ("ctrl", self.model.nu)):
            if key not in state:
                raise KeyError(f"initial state: missing key {key!r}")
            arr = np.asarray(state[key], dtype=np.float64)
            if arr.shape != (size,):
                raise ValueError(f"initial state[{key!r}]: shape {arr.shape}, expected ({size},) for {self.task}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = np.asarray(state["qpos"], dtype=np.float64)
        self.data.qvel[:] = np.asarray(state["qvel"], dtype=np.float64)
        self.data.ctrl[:] = np.asarray(state["ctrl"], dtype=np.float64)
        if state.get("qacc_warmstart") is not None:  # makes replay bit-exact after a failure-state prefix
            self.data.qacc_warmstart[:] = np.asarray(state["qacc_warmstart"], dtype=np.float64)
        mujoco.mj_forward(self.model, self.data)

    def _default_state(self) -> None:
        self._reset_arms()
        d = self.data
        for name, pose in sample_object_poses(self.spec_task, self.init, self._rng).items():
            ob = self.objects[name]
            d.qpos[ob.qpos:ob.qpos + 7] = pose
        mujoco.mj_forward(self.model, d)

    def _reset_arms(self) -> None:
        """Reset the physics; arms at gym-aloha's start pose plus the init's joint noise."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        noise = arm_start_noise(self.init, self._rng)
        for k, side in enumerate(ARM_SIDES):
            arm = self.arms[side]
            q = START_ARM_QPOS + noise[k]
            d.qpos[arm.qpos] = q
            d.qpos[arm.finger_qpos[0]] = START_FINGER
            d.qpos[arm.finger_qpos[1]] = -START_FINGER
            d.ctrl[arm.ctrl[:6]] = q
            d.ctrl[arm.ctrl[6]] = START_FINGER
            d.ctrl[arm.ctrl[7]] = -START_FINGER

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode: sampled from `init`, or `options["failure_state"]`, or an exact
        `options["initial_state"]` ({qpos, qvel, ctrl}, as recorded in datasets for replay)."""
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._perturb_rng = _perturbation_stream(seed, self._rng)
        self.episode_seed = seed
        options = dict(options or {})
        unknown = sorted(set(options) - {"failure_state", "initial_state"})
        if unknown:
            raise KeyError(f"reset options: unknown key(s) {unknown}; expected 'failure_state' or 'initial_state'")
        self.model.geom_friction[:] = self._base_friction
        self.model.geom_priority[:] = self._base_priority
        self._slip_left = 0
        if options.get("initial_state") is not None:
            self.set_state(options["initial_state"])
        else:
            self._default_state()
            name = options.get("failure_state")
            if name is not None:
                self.family.apply_failure_state(self, name, self._rng)
        self.step_count = 0
        self.tracker = self._new_tracker()
        self.facts = self.reader.read(self.data)
        self.tracker.update(self.facts)
        self.tracker.steps_in_stage = 0
        self.last_action = self.current_action()
        self._done_success = False
        self.diverged = False
        return self._observation(), self._info()

    def current_action(self) -> np.ndarray:
        """The action that holds the current commanded targets (ctrl in the action layout)."""
        out = []
        for side in ARM_SIDES:
            arm = self.arms[side]
            out.append(self.data.ctrl[arm.ctrl[:6]])
            out.append([normalize_gripper(self.data.ctrl[arm.ctrl[6]])])
        return np.concatenate(out).astype(np.float32)

    def validate_action(self, action: Any) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"{self.task}: action shape {a.shape}, expected ({ACTION_DIM},) "
                             "= [left 6 joints, left gripper, right 6 joints, right gripper]")
        if not np.all(np.isfinite(a)):
            bad = np.nonzero(~np.isfinite(a))[0].tolist()
            raise ValueError(f"{self.task}: action has non-finite values at indices {bad}")
        lo, hi = self.action_space.low, self.action_space.high
        outside = np.nonzero((a < lo - 1e-6) | (a > hi + 1e-6))[0]
        if len(outside):
            if self.out_of_range == "error":
                i = int(outside[0])
                raise ValueError(f"{self.task}: action[{i}]={a[i]:.4g} outside [{lo[i]:.4g}, {hi[i]:.4g}] "
                                 f"(indices out of range: {outside.tolist()}); clip it yourself or make the "
                                 "env with out_of_range='clip'")
            a = np.clip(a, lo, hi)
        return a

    def apply_action(self, a: np.ndarray) -> None:
        d = self.data
        for k, side in enumerate(ARM_SIDES):
            arm = self.arms[side]
            block = a[7 * k: 7 * k + 7]
            d.ctrl[arm.ctrl[:6]] = block[:6]
            finger = unnormalize_gripper(block[6])
            d.ctrl[arm.ctrl[6]] = finger
            d.ctrl[arm.ctrl[7]] = -finger

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        a = self.validate_action(action)
        self.last_action = a.astype(np.float32)
        p = self.perturbations
        if p.action_noise > 0:
            a = a + self._perturb_rng.normal(0.0, p.action_noise, size=a.shape)
        self.apply_action(a)
        self.tracker.note_gripper(self.data, self.arms, self.objects, {"left": a[6], "right": a[13]})
        warned = unstable_warnings(self.data)
        mujoco.mj_step(self.model, self.data, nstep=N_SUBSTEPS)
        self.step_count += 1
        if self.diverged or unstable_warnings(self.data) > warned:
            # MuJoCo met NaN/Inf/huge values and reset the state to the model's defaults: what follows is not
            # this episode. It ends here, unscored from now on, and says why (end_reason "simulation_unstable").
            self.diverged = True
            return self._observation(), 0.0, True, False, self._info()
        self.facts = self.reader.read(self.data)
        if p.active:
            self._perturb(self.facts)
        prev = self.tracker.score
        self.tracker.update(self.facts)
        ok = self.tracker.succeeded
        self._done_success = self._done_success or ok
        reward = (self.tracker.score - prev) / 100.0
        terminated = bool(ok)
        truncated = (not terminated) and self.step_count >= self.max_steps
        return self._observation(), float(reward), terminated, bool(truncated), self._info()

    def _perturb(self, f: Facts) -> None:
        p, m, d = self.perturbations, self.model, self.data
        if self._slip_left > 0:
            self._slip_left -= 1
            if self._slip_left == 0:
                m.geom_friction[:] = self._base_friction
                m.geom_priority[:] = self._base_priority
        for name, ob in self.objects.items():
            # Draw every number every step, used or not: step t of a seeded episode then sees the
            # same slip and push draws whatever the policy did before, so trials are paired.
            slip_u, push_u, push_angle = self._perturb_rng.random(3)
            held = any(f.grasp[(s, name)] for s in ARM_SIDES) and f.lifted[name]
            if held and self._slip_left == 0 and p.slip_prob > 0 and slip_u < p.slip_prob:
                # MuJoCo mixes friction by max unless a geom has priority: give the object priority
                # so its low friction, not the fingers', governs the contact.
                m.geom_friction[ob.geoms, 0] = p.slip_friction
                m.geom_priority[ob.geoms] = 10
                self._slip_left = p.slip_steps
            if f.on_table[name] and not any(f.touch[(s, name)] for s in ARM_SIDES) and p.push_prob > 0 \
                    and push_u < p.push_prob:
                ang = 2 * np.pi * push_angle
                d.qvel[ob.dof:ob.dof + 2] += p.push_speed * np.array([np.cos(ang), np.sin(ang)])

    # ----------------------------------------------------------------- observations
    def joint_state(self) -> np.ndarray:
        out = []
        for side in ARM_SIDES:
            arm = self.arms[side]
            out.append(self.data.qpos[arm.qpos])
            out.append([normalize_gripper(self.data.qpos[arm.finger_qpos[0]])])
        return np.concatenate(out).astype(np.float32)

    def environment_state(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[ob.qpos:ob.qpos + 7] for ob in self.objects.values()]
                              ).astype(np.float32)

    def _observation(self) -> dict[str, np.ndarray]:
        obs = {STATE_KEY: self.joint_state()}
        if self.exposes_environment_state:
            obs[ENV_KEY] = self.environment_state()
        if self.obs_mode == "pixels":
            for cam in self.cameras:
                obs[camera_key(cam)] = self.render_camera(cam)
        return obs

    def _info(self) -> dict[str, Any]:
        t = self.tracker
        # `stage` is debounced live (chi0.sim.stages.LiveStages); `stage_raw` is the detector's
        # reading, which post-hoc labelling cleans with hindsight (no lag)
        return {"is_success": bool(self._done_success), "score": t.score, "stage": t.stage,
                "stage_raw": t.raw_stage, "stage_progress": float(t.stage_progress), "milestones": list(t.reached),
                "retries": t.retries, "step": self.step_count, "drops": list(t.drops),
                # why the episode can no longer succeed (the family's hook), or None: early ends read it
                "hopeless": UNSTABLE if self.diverged else self.family.hopeless_reason(self)}

    def render_camera(self, camera: str, size: tuple[int, int] | None = None) -> np.ndarray:
        h, w = size or self.image_size
        if self._renderer is None or (self._renderer.height, self._renderer.width) != (h, w):
            ensure_headless_gl()
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = mujoco.Renderer(self.model, h, w)
            _LIVE_ENVS.add(self)
            global _CLOSE_REGISTERED
            if not _CLOSE_REGISTERED:
                atexit.register(_close_renderers)
                _CLOSE_REGISTERED = True
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def render(self) -> np.ndarray:
        return self.render_camera(self.cameras[0] if self.cameras else "top")

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


PERTURBATION_STREAM = 0x5EED_9E27
"""Mixed into the episode seed for the perturbation generator (kept apart from initial-state draws)."""


def _perturbation_stream(seed: int | None, rng: np.random.Generator) -> np.random.Generator:
    """The episode's perturbation generator: a function of the episode seed alone.

    Initial-state sampling and failure states draw from `rng`; perturbations draw from this
    stream, a fixed amount per control step, so two policies run from the same seed meet the
    same initial state and the same slip/push/noise sequence (paired trials), however
    differently they move.
    """
    if seed is None:
        return np.random.default_rng(rng.integers(2**63))
    return np.random.default_rng([int(seed), PERTURBATION_STREAM])
