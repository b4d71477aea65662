"""towel_fold / towel_fold_mirrored (garment, MuJoCo flexcomp): fold a towel in half.

Stages: 0 grasp two adjacent corners (one per arm), 1 lift and spread the towel, 2 fold it in half
onto the far edge, 3 release and smooth. The mirrored task places the towel at mirrored x (right of
centre -> left of centre); the arms keep their corners. Modules: `cloth` (model, grasp pin,
descriptor, geometry, success, vertex mirroring), `env` (TowelFoldEnv: scene facts, milestones,
stages, inits), `expert` (the scripted fold), `failures` (its failure states); docs/sim.md.
"""

from __future__ import annotations

from chi0.sim.family import MirrorMap, TaskFamily
from chi0.sim.scoring import Rubric
from chi0.sim.spec import TaskSpec, task_pair
from chi0.sim.tasks.towel.cloth import CORNERS, TowelConfig, mirror_descriptor, mirror_towel_vertices
from chi0.sim.tasks.towel.env import TowelFacts, TowelFoldEnv, towel_conditions, towel_on_floor, towel_stage
from chi0.sim.tasks.towel.expert import TowelFoldExpert
from chi0.sim.tasks.towel.failures import FAILURE_STATES

# both near corners pinned, lifted and spread, laid on the far corners, released and settled
MILESTONES = {"grasp": 25, "lift": 20, "fold": 30, "release": 25}
_PROMPT = "Grasp the two near corners of the towel, lift and spread it, fold it in half onto the far edge, " \
          "and release it."

# no rigid objects: the towel's descriptor is the environment state
SPECS = task_pair("towel_fold", roles={"left_corner": "left", "right_corner": "right"}, swap_roles=False,
                  milestones=MILESTONES, prompts=(_PROMPT, _PROMPT), objects=(), num_stages=4, max_steps=2750, operator_max_steps=3500,
                  nominal_stage_steps=(330, 235, 355, 50))


def _conditions(spec: TaskSpec, f: TowelFacts) -> dict[str, bool]:
    return towel_conditions(f)


def _stage(spec: TaskSpec, f: TowelFacts) -> int:
    return towel_stage(f, TowelConfig().size)


FAMILY = TaskFamily(
    name="towel_fold", specs=SPECS, env_class=TowelFoldEnv, expert=TowelFoldExpert, failure_states=FAILURE_STATES,
    # the cloth descriptor (cloth.Towel.descriptor): four corners and the centroid
    state_names=tuple(f"{p}_{c}" for p in (*CORNERS, "centroid") for c in ("x", "y", "z")),
    mirror=MirrorMap(environment_state=mirror_descriptor, object_qpos=mirror_towel_vertices,
                     object_qvel=mirror_towel_vertices),
    stages=("grasp", "lift and spread", "fold", "release and smooth"), rubric=Rubric(_conditions, _stage, goal="release"),
    hopeless=towel_on_floor,
    # a slow operator's first grasp of two corners took up to 28 s of retries (no milestone, no stage until
    # both corners are pinned) before a fold that succeeded; 1.6x that (docs/eval.md "Early ends")
    no_progress_s=45.0,
    perturbations=("action_noise",))  # slips and pushes act on rigid objects' friction and velocity
