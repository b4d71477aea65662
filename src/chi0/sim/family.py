"""`TaskFamily`: everything chi0.sim knows about one family of tasks, as one frozen registry entry.

A family (transfer_cube, insertion, handover_bin, towel_fold) is a task and its mirror image. Its
module under chi0.sim.tasks builds one `TaskFamily`, and the registry (chi0.sim.tasks) lists it:
`make_env`, `make_expert`, `apply_failure_state`, the dataset features, mirroring and the rubric are
lookups in it, never `if` chains on a task name. This module sits below the families and the shared
machinery (it imports neither), so the import graph has no circle.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from chi0.data.augment import mirror_poses
from chi0.sim.perturb import ACTING
from chi0.sim.scoring import Rubric
from chi0.sim.spec import TABLE_Z, TaskSpec

FailureState = Callable[[Any, np.random.Generator], None]
"""(env freshly reset to a sampled initial state, its seeded generator) -> None: put it in the failure."""

Hopeless = Callable[[Any], str | None]
"""env after a step (or reset) -> why its trial can no longer succeed ("object_off_table", ...), or None.

Read by the env into every step's `info["hopeless"]`; the deploy episode loop ends a trial on it when
early ends are on (chi0.deploy.episode, docs/eval.md "Early ends"). It must only name states no policy
can recover from: a trial it ends is scored as the failure it already was."""

OFF_TABLE_DEPTH = 0.1
"""m: an object whose centre is this far below the table top has fallen past the table's edge. The
scenes have no floor (gym-aloha's table is the only surface), so such an object falls for good."""


def objects_off_table(env: Any) -> str | None:
    """Rigid families: every object is needed for success, so one that fell off the table ends it."""
    for ob in env.objects.values():
        if env.data.xpos[ob.body][2] < TABLE_Z - OFF_TABLE_DEPTH:
            return "object_off_table"
    return None


@dataclass(frozen=True)
class MirrorMap:
    """How a family's object state maps through the plane x = 0 (the arms are chi0.sim.mirror's).

    `environment_state`: `[..., D]` observation.environment_state rows; `object_qpos` / `object_qvel`:
    the physics-state tails after the two arms (qpos[16:], qvel[16:])."""

    environment_state: Callable[[np.ndarray], np.ndarray]
    object_qpos: Callable[[np.ndarray], np.ndarray]
    object_qvel: Callable[[np.ndarray], np.ndarray]


def mirror_free_joint_velocities(qvel: np.ndarray) -> np.ndarray:
    """Mirror the [6·K] velocities of K free joints: linear x, angular y and z (pseudo-vector) flip."""
    vel = np.array(qvel, dtype=np.float64, copy=True)
    for k in range(len(vel) // 6):
        vel[6 * k] *= -1  # linear x
        vel[6 * k + 4] *= -1  # angular y (pseudo-vector)
        vel[6 * k + 5] *= -1  # angular z
    return vel


def rigid_state_names(objects: tuple[str, ...]) -> tuple[str, ...]:
    """observation.environment_state column names for rigid objects: each object's pose, in order."""
    return tuple(f"{o}_{c}" for o in objects for c in ("x", "y", "z", "qw", "qx", "qy", "qz"))


RIGID_MIRROR = MirrorMap(environment_state=mirror_poses, object_qpos=mirror_poses,
                         object_qvel=mirror_free_joint_velocities)
"""Rigid objects on free joints: poses `[x y z qw qx qy qz]` per object, 6 velocities per object."""


@dataclass(frozen=True)
class TaskFamily:
    """One registry entry (see the module docstring and docs/sim.md "Adding a task family")."""

    name: str
    specs: tuple[TaskSpec, ...]  # its tasks: the original, then the mirrored one (chi0.sim.spec.task_pair)
    env_class: type  # an AlohaSimEnv subclass: (task, *, family, **make_env kwargs) -> env
    expert: Callable[[Any], Any]  # env -> the closed-loop scripted expert (a chi0.sim.expert.Expert)
    failure_states: Mapping[str, FailureState]  # name -> how to reach it, in the order `FAILURE_STATES` lists
    state_names: tuple[str, ...]  # names of observation.environment_state's columns (dataset features)
    mirror: MirrorMap
    stages: tuple[str, ...]  # the stage names, stage index order (ground truth for Stage Advantage)
    rubric: Rubric  # milestone conditions, stage detector, goal and prerequisites
    hopeless: Hopeless | None = None  # why a trial can no longer succeed (None: never says so)
    no_progress_s: float | None = None  # seconds without progress that end a trial early; None: evaluation's default
    perturbations: tuple[str, ...] = ACTING  # the `Perturbations` fields that act on this family's scene

    def __post_init__(self) -> None:
        for spec in self.specs:
            if spec.base != self.name:
                raise ValueError(f"task family {self.name!r}: task {spec.name!r} names family {spec.base!r}")
            if spec.num_stages != len(self.stages) or len(spec.nominal_stage_steps) != len(self.stages):
                raise ValueError(f"task family {self.name!r}: {spec.name} has {spec.num_stages} stages and "
                                 f"{len(spec.nominal_stage_steps)} nominal lengths, expected {len(self.stages)} "
                                 f"({', '.join(self.stages)})")
            if sum(spec.milestones.values()) != 100 or self.rubric.goal not in spec.milestones:
                raise ValueError(f"task family {self.name!r}: {spec.name}'s milestones must sum to 100 and "
                                 f"hold the goal {self.rubric.goal!r}; got {spec.milestones}")

    def check_perturbations(self, perturbations: Any) -> None:
        """Refuse perturbations this family's scene cannot apply, before any episode runs (a recipe
        would otherwise meet the error hours in, at its first perturbed trial)."""
        unsupported = [n for n in ACTING if getattr(perturbations, n) > 0 and n not in self.perturbations]
        if unsupported:
            raise ValueError(f"task family {self.name!r}: {', '.join(unsupported)} do(es) not act on its scene; "
                             f"it supports {', '.join(self.perturbations) or 'no perturbations'}")

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    def spec(self, task: str) -> TaskSpec:
        for s in self.specs:
            if s.name == task:
                return s
        raise KeyError(f"task {task!r} is not in family {self.name!r}; expected one of {', '.join(self.tasks)}")

    def mirror_of(self, task: str) -> str:
        """The task whose episodes are the mirror images of `task`'s."""
        spec = self.spec(task)
        return next(s.name for s in self.specs if s.mirrored != spec.mirrored)

    def hopeless_reason(self, env: Any) -> str | None:
        """Why `env`'s episode can no longer succeed, or None (always None without a `hopeless` hook)."""
        return None if self.hopeless is None else self.hopeless(env)

    def apply_failure_state(self, env: Any, name: str, rng: np.random.Generator) -> None:
        """Put `env` (freshly reset to a sampled initial state) into failure state `name`."""
        if name not in self.failure_states:
            raise KeyError(f"unknown failure state {name!r} for task {env.task}; expected one of "
                           f"{', '.join(self.failure_states)}")
        self.failure_states[name](env, rng)
        mujoco.mj_forward(env.model, env.data)
