"""The registry of task families: lookups, entry checks, the import graph, and docs/sim.md's example family."""

from __future__ import annotations

import ast
import dataclasses
import re
import types
from pathlib import Path

import numpy as np
import pytest

import chi0.sim as sim
from chi0.sim.collect import CollectConfig, features_for
from chi0.sim.family import TaskFamily
from chi0.sim.mirror import mirror_episode, mirrored_task
from chi0.sim.tasks import FAMILIES, TASKS, _register, get_family, get_task

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "src" / "chi0" / "sim"


def test_every_task_has_one_family_and_the_tables_agree() -> None:
    assert set(FAMILIES) == {"transfer_cube", "insertion", "handover_bin", "towel_fold"}
    assert sorted(TASKS) == sorted(t for f in FAMILIES.values() for t in f.tasks)
    for task in TASKS:
        family = get_family(task)
        spec = get_task(task)
        assert family.spec(task) is spec and spec.base == family.name
        assert sim.NUM_STAGES[task] == len(family.stages) == spec.num_stages
        assert sim.FAILURE_STATES[task] == tuple(family.failure_states)
        assert sim.MILESTONES[task] == spec.milestones and sim.TASK_PROMPTS[task] == spec.prompt
        assert features_for(CollectConfig(task=task))["observation.environment_state"]["names"] == \
            list(family.state_names)
        assert mirrored_task(mirrored_task(task)) == task and get_family(mirrored_task(task)) is family


def test_lookups_name_the_unknown_task() -> None:
    with pytest.raises(KeyError, match="unknown sim task 'fold_shirt'"):
        get_family("fold_shirt")
    with pytest.raises(KeyError, match="unknown sim task"):
        sim.make_env("fold_shirt")
    with pytest.raises(KeyError, match="not in family 'insertion'"):
        FAMILIES["insertion"].spec("transfer_cube")


def test_a_second_family_of_a_name_is_refused() -> None:
    with pytest.raises(ValueError, match="registered already"):
        _register(FAMILIES["insertion"])
    renamed = dataclasses.replace(FAMILIES["insertion"], name="insertion_two",
                                  specs=tuple(dataclasses.replace(s, base="insertion_two")
                                              for s in FAMILIES["insertion"].specs))
    with pytest.raises(ValueError, match="belong to another family"):
        _register(renamed)


def test_an_inconsistent_entry_is_refused_when_built() -> None:
    tc = FAMILIES["transfer_cube"]
    with pytest.raises(ValueError, match="expected 3"):
        dataclasses.replace(tc, stages=("a", "b", "c"))
    with pytest.raises(ValueError, match="sum to 100"):
        dataclasses.replace(tc, specs=tuple(dataclasses.replace(s, milestones={"grasp": 50, "release": 30})
                                            for s in tc.specs))


def _sim_imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):  # every import, function-level ones included
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("chi0.sim"):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("chi0.sim"))
    return out


def test_the_import_graph_of_sim_has_no_circle() -> None:
    mods = {}
    for f in SIM.rglob("*.py"):
        name = ".".join(f.relative_to(ROOT / "src").with_suffix("").parts).removesuffix(".__init__")
        mods[name] = f
    edges = {m: {t for t in _sim_imports(f) if t in mods and t != m} for m, f in mods.items()}
    done: set[str] = set()

    def visit(m: str, path: tuple[str, ...]) -> None:
        if m in path:
            raise AssertionError(f"import circle: {' -> '.join((*path[path.index(m):], m))}")
        if m in done:
            return
        for t in sorted(edges[m]):
            visit(t, (*path, m))
        done.add(m)

    for m in sorted(mods):
        visit(m, ())


def test_no_family_is_chosen_by_name_outside_its_own_module() -> None:
    """Which family a task belongs to is the registry's business: no `if` on a task name, or on the
    family name, and no guessing it from an array's shape, in the shared modules."""
    pattern = re.compile(r"\.base\s*[!=]=|==\s*\"(transfer_cube|insertion|handover_bin|towel_fold)|"
                         r"_mirrored\"\)|is_towel|towel_fold\"")
    shared = [f for f in SIM.rglob("*.py") if "tasks" not in f.relative_to(SIM).parts]
    hits = [f"{f.relative_to(ROOT)}:{n}" for f in shared for n, line in enumerate(f.read_text().splitlines(), 1)
            if pattern.search(line) and "family.py" not in f.name]
    assert not hits, hits


def _docs_example() -> types.ModuleType:
    """The example family of docs/sim.md ("Adding a task family"), executed as a module."""
    text = (ROOT / "docs" / "sim.md").read_text()
    section = text[text.index("### Adding a task family"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    module = types.ModuleType("lift_cube_example")
    exec(compile(code, "docs/sim.md:lift_cube", "exec"), module.__dict__)  # the documented example, as written
    return module


def test_the_documented_example_family_works() -> None:
    family: TaskFamily = _docs_example().FAMILY
    assert family.tasks == ("lift_cube", "lift_cube_mirrored")
    for task, seed in (("lift_cube", 0), ("lift_cube_mirrored", 1)):
        env = family.env_class(task, family=family)  # what make_env does once the family is registered
        obs, _ = env.reset(seed=seed)
        expert = family.expert(env)
        for _ in range(env.max_steps):
            obs, _, terminated, truncated, info = env.step(expert.act())
            if terminated or truncated:
                break
        assert info["is_success"] and info["score"] == 100 and info["milestones"] == ["grasp", "lift"], info
        assert info["stage_raw"] == 1  # the rubric's stage: the cube is held in the air
        obs, _ = env.reset(seed=seed, options={"failure_state": "cube_rotated"})
        assert obs["observation.environment_state"].shape == (len(family.state_names),)
        assert abs(obs["observation.environment_state"][3]) < 0.99  # the cube is turned (qw = cos(yaw / 2))
        mirrored = mirror_episode({"observation.environment_state": obs["observation.environment_state"]},
                                  "transfer_cube")  # the same rigid mirror map
        np.testing.assert_allclose(family.mirror.environment_state(obs["observation.environment_state"]),
                                   mirrored["observation.environment_state"])
        env.close()
