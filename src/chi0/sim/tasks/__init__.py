"""The registry of task families: one `TaskFamily` per family, and the lookups built on it.

Each family lives in one module (or folder) here and exports `FAMILY`, a frozen
`chi0.sim.family.TaskFamily` holding its task specs (original and mirrored), env class, scripted
expert, failure states, environment-state names, mirror map, stage names and rubric. `FAMILIES` below
is the registry; `make_env`, `make_expert`, `apply_failure_state`, the collected features
(chi0.sim.collect), mirroring (chi0.sim.mirror) and scoring look a task's family up in it, so adding a
family is one module and one line in `_REGISTERED` (docs/sim.md "Adding a task family").

Families: transfer_cube (pick, hand over), insertion (grasp, lift and align, insert), handover_bin
(three cubes handed over into a bin, 6 stages), towel_fold (garment: grasp, lift and spread, fold,
release and smooth). The shared machinery — base env, arm control and plans, scene facts and
rubrics, IK, perturbations, init distributions — lives below them in chi0.sim.
"""

from __future__ import annotations

from typing import Any

from chi0.sim.env import AlohaSimEnv
from chi0.sim.expert import Expert
from chi0.sim.family import TaskFamily
from chi0.sim.perturb import Perturbations
from chi0.sim.spec import INITS, TaskSpec, check_init
from chi0.sim.tasks.handover_bin import FAMILY as HANDOVER_BIN
from chi0.sim.tasks.insertion import FAMILY as INSERTION
from chi0.sim.tasks.towel import FAMILY as TOWEL_FOLD
from chi0.sim.tasks.transfer_cube import FAMILY as TRANSFER_CUBE

__all__ = ["FAILURE_STATES", "FAMILIES", "INITS", "MILESTONES", "NUM_STAGES", "TASKS", "TASK_PROMPTS", "TASK_SPECS",
           "TaskFamily", "TaskSpec", "apply_failure_state", "check_init", "get_family", "get_task", "make_env",
           "make_expert", "mirrored_task"]

FAMILIES: dict[str, TaskFamily] = {}
_FAMILY_OF_TASK: dict[str, TaskFamily] = {}


def _register(family: TaskFamily) -> None:
    """Add a family to the registry (its name and task names must be new). Only at import, from
    `_REGISTERED`: the tables below are built once from it."""
    if family.name in FAMILIES:
        raise ValueError(f"task family {family.name!r} is registered already")
    taken = sorted(t for t in family.tasks if t in _FAMILY_OF_TASK)
    if taken:
        raise ValueError(f"task family {family.name!r}: task(s) {taken} belong to another family already")
    FAMILIES[family.name] = family
    _FAMILY_OF_TASK.update(dict.fromkeys(family.tasks, family))


_REGISTERED = (TRANSFER_CUBE, INSERTION, HANDOVER_BIN, TOWEL_FOLD)  # the registry: one entry per family
for _family in _REGISTERED:
    _register(_family)

TASKS: tuple[str, ...] = tuple(_FAMILY_OF_TASK)
TASK_SPECS: dict[str, TaskSpec] = {t: f.spec(t) for t, f in _FAMILY_OF_TASK.items()}
# The language instruction recorded as each frame's `task` (LeRobot) and given to policies.
TASK_PROMPTS: dict[str, str] = {t: s.prompt for t, s in TASK_SPECS.items()}
MILESTONES: dict[str, dict[str, int]] = {t: s.milestones for t, s in TASK_SPECS.items()}
NUM_STAGES: dict[str, int] = {t: s.num_stages for t, s in TASK_SPECS.items()}
FAILURE_STATES: dict[str, tuple[str, ...]] = {t: tuple(f.failure_states) for t, f in _FAMILY_OF_TASK.items()}


def get_family(task: str) -> TaskFamily:
    """The family of `task` (a task name such as "insertion_mirrored", or a family name)."""
    family = _FAMILY_OF_TASK.get(task) or FAMILIES.get(task)
    if family is None:
        raise KeyError(f"unknown sim task {task!r}; expected one of {', '.join(TASKS)}")
    return family


def get_task(task: str) -> TaskSpec:
    if task not in TASK_SPECS:
        raise KeyError(f"unknown sim task {task!r}; expected one of {', '.join(TASKS)}")
    return TASK_SPECS[task]


def mirrored_task(task: str) -> str:
    """The task whose episodes are the mirror images of `task`'s."""
    return get_family(task).mirror_of(task)


def make_env(task: str, *, obs: str = "state", init: str = "default",
             perturbations: Perturbations | dict[str, Any] | None = None, seed: int | None = None,
             image_size: tuple[int, int] = (96, 128), cameras: tuple[str, ...] | list[str] = ("top",),
             max_steps: int | None = None, out_of_range: str = "error", privileged: bool = False) -> AlohaSimEnv:
    """A gym-aloha task as a gymnasium env (see docs/sim.md): its family's env class.

    `out_of_range`: what to do with an action outside `action_space` (joint limits, grippers
    in [0, 1]): "error" (default; never a silent clip) or "clip" (explicit opt-in).
    `privileged`: with obs="pixels", also give `observation.environment_state` (simulator-only
    object poses). Off by default: a pixel policy sees cameras and joints, as on a robot. State
    mode always gives it (the low-dimensional benchmark, like robomimic's low_dim).
    """
    family = get_family(task)
    return family.env_class(task, family=family, obs=obs, init=init, perturbations=perturbations, seed=seed,
                            image_size=image_size, cameras=cameras, max_steps=max_steps, out_of_range=out_of_range,
                            privileged=privileged)


def make_expert(env: Any) -> Expert:
    """The scripted expert for `env`'s task (acts from whatever state the env is in)."""
    inner = getattr(env, "unwrapped", env)
    if not isinstance(inner, AlohaSimEnv):
        raise TypeError(f"make_expert: expected a chi0.sim env, got {type(inner).__name__}")
    return inner.family.expert(inner)


def apply_failure_state(env: Any, name: str, rng: Any) -> None:
    """Put `env` (freshly reset to a sampled initial state) into failure state `name` of its family."""
    getattr(env, "unwrapped", env).family.apply_failure_state(env, name, rng)
