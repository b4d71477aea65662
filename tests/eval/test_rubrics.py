"""Rubrics: the shipped tables, scoring, and validation errors that name the rubric and milestone."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

from chi0.eval.rubrics import Rubric, RubricSet, builtin_rubrics, find_rubric, load_rubric

# The paper's LaTeX source is not shipped (it is the authors' text); point CHI0_PAPER_SOURCE at it to check.
REFERENCE = Path(os.environ.get("CHI0_PAPER_SOURCE", ""))  # unset: Path("") is a folder, so the test skips


def test_shipped_rubrics_are_valid_and_cover_the_tasks() -> None:
    rubrics = builtin_rubrics()
    for name in ("task_a", "task_b_tshirt", "task_b_shirt", "task_c", "transfer_cube", "insertion"):
        assert name in rubrics
        assert sum(rubrics[name].milestones.values()) == pytest.approx(100.0)
    assert find_rubric("transfer_cube_mirrored") is rubrics["transfer_cube"]
    assert find_rubric("insertion_mirrored") is rubrics["insertion"]


@pytest.mark.skipif(not REFERENCE.is_file(), reason="paper source not shipped: set CHI0_PAPER_SOURCE to its LaTeX")
def test_paper_rubric_credits_match_the_score_table() -> None:
    text = REFERENCE.read_text(encoding="utf-8")
    table = text[text.index(r"\label{tab:supp_score}"):]
    table = table[:table.index(r"\end{tabular}")]
    # Credits per task block, in order, as the LaTeX table lists them.
    blocks = re.split(r"\\midrule", table)[1:]
    credits = [[int(c) for c in re.findall(r"&\s*\+(\d+)", b)] for b in blocks]
    credits = [c for c in credits if c]
    expected = [list(builtin_rubrics()[n].milestones.values())
                for n in ("task_a", "task_b_tshirt", "task_b_shirt", "task_c")]
    assert credits == expected


def test_score_sums_credits_of_distinct_milestones() -> None:
    r = builtin_rubrics()["task_a"]
    assert r.score([]) == 0.0
    assert r.score(["flatten_garment", "fold_1"]) == 60.0
    assert r.score(["fold_1", "fold_1"]) == 20.0
    assert r.score(list(r.milestones)) == 100.0
    with pytest.raises(ValueError, match=r"t\.jsonl:4: unknown milestone\(s\) \['fold_4'\] for rubric 'task_a'"):
        r.score(["fold_1", "fold_4"], where="t.jsonl:4")


def _write(path: Path, obj: object) -> Path:
    path.write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return path


def test_validation_errors_name_rubric_and_milestone(tmp_path: Path) -> None:
    p = _write(tmp_path / "r.json", {"name": "mine", "milestones": {"a": 50, "b": 40}})
    with pytest.raises(ValueError, match=r"rubric 'mine' \(.*r\.json\): milestone credits sum to 90, expected 100"):
        load_rubric(p)
    p = _write(tmp_path / "r.json", {"name": "mine", "milestones": {"a": 110, "b": -10}})
    with pytest.raises(ValueError, match=r"rubric 'mine'.*milestone 'b' has credit -10"):
        load_rubric(p)
    p = _write(tmp_path / "r.json", {"name": "mine", "milestones": {"a": "50", "b": 50}})
    with pytest.raises(ValueError, match=r"milestone 'a' has credit '50'"):
        load_rubric(p)
    p = _write(tmp_path / "r.json", '{"name": "mine", "milestones": {"a": 50, "a": 50}}')
    with pytest.raises(ValueError, match=r"key 'a' appears twice"):
        load_rubric(p)
    p = _write(tmp_path / "r.json", {"milestones": {"a": 100}})
    with pytest.raises(ValueError, match=r"r\.json: rubric is missing 'name'"):
        load_rubric(p)
    p = _write(tmp_path / "r.json", {"name": "mine", "milestones": {"a": 100}, "credits": 3})
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['credits'\]"):
        load_rubric(p)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_rubric(tmp_path / "missing.json")


def test_custom_rubric_overrides_and_aliases(tmp_path: Path) -> None:
    p = _write(tmp_path / "r.json", {"name": "task_a", "aliases": ["fold_shirt"],
                                     "milestones": {"done": 100}})
    rs = RubricSet.from_files([p])
    assert rs.get("task_a").milestones == {"done": 100}
    assert rs.get("fold_shirt") is rs.get("task_a")
    assert rs.get("task_c") is builtin_rubrics()["task_c"]
    assert RubricSet.from_files([p], include_builtin=False).get("task_c") is None
    r = Rubric(name="x", milestones={"a": 33.3, "b": 33.3, "c": 33.4})
    assert r.score(["a", "c"]) == pytest.approx(66.7)


def test_benchmark_rubrics_match_the_simulator() -> None:
    sim = pytest.importorskip("chi0.sim")
    milestones = getattr(sim, "MILESTONES", None)
    if milestones is None:  # the package __init__ may not re-export it yet
        milestones = getattr(pytest.importorskip("chi0.sim.tasks"), "MILESTONES", None)
    if milestones is None:
        pytest.skip("chi0.sim.MILESTONES not defined yet")
    for task, credits in milestones.items():
        rubric = find_rubric(task)
        assert rubric is not None, f"no shipped rubric for sim task {task!r}"
        assert dict(rubric.milestones) == dict(credits), task
