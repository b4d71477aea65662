"""Simulated dual-arm benchmark on gym-aloha (MuJoCo ALOHA); knows nothing of policies.

`make_env(task, ...)` gives a gymnasium env with LeRobot observation keys; `make_expert(env)`
a closed-loop scripted expert that acts from any state. Both are lookups in the registry of task
families (`chi0.sim.tasks`, `FAMILIES`). See docs/sim.md.
"""

# ruff: noqa: E402  (the GL backend must be chosen before anything imports mujoco)
import logging as _logging
import os as _os
import sys as _sys

_logging.getLogger("OpenGL").setLevel(_logging.WARNING)  # PyOpenGL's INFO chatter on import

if "mujoco" not in _sys.modules and not _os.environ.get("MUJOCO_GL"):
    # MuJoCo picks its GL backend once, at import: choose a headless one (egl, then osmesa) first.
    from chi0.utils.gl import ensure_headless_gl as _ensure_gl

    _ensure_gl()

from chi0.sim.env import ACTION_DIM, CAMERAS, AlohaSimEnv
from chi0.sim.expert import Expert
from chi0.sim.family import TaskFamily
from chi0.sim.mirror import aloha_mirror_sign_map, mirror_episode
from chi0.sim.perturb import Perturbations
from chi0.sim.replay import replay_dataset
from chi0.sim.robot import HostedSimRobot, SimRobot, task_prompt
from chi0.sim.tasks import (
    FAILURE_STATES,
    FAMILIES,
    INITS,
    MILESTONES,
    NUM_STAGES,
    TASK_PROMPTS,
    TASKS,
    apply_failure_state,
    get_family,
    make_env,
    make_expert,
)

__all__ = [
    "ACTION_DIM",
    "CAMERAS",
    "FAILURE_STATES",
    "FAMILIES",
    "INITS",
    "MILESTONES",
    "NUM_STAGES",
    "TASKS",
    "TASK_PROMPTS",
    "AlohaSimEnv",
    "Expert",
    "HostedSimRobot",
    "Perturbations",
    "SimRobot",
    "TaskFamily",
    "aloha_mirror_sign_map",
    "apply_failure_state",
    "get_family",
    "make_env",
    "make_expert",
    "mirror_episode",
    "replay_dataset",
    "task_prompt",
]
