from __future__ import annotations

import json
from pathlib import Path

import pytest

from chi0.recipe.runner import Step, StepRunner


def _steps(calls: list[str], fail_at: str | None = None, scale: int = 1) -> list[Step]:
    def make(name: str):
        def fn(folder: Path, prev: dict) -> dict:
            calls.append(name)
            if name == fail_at:
                raise RuntimeError(f"{name} interrupted")
            (folder / "out.txt").write_text(name)
            total = sum(v["value"] for v in prev.values())
            return {"value": total + scale}
        return fn

    return [Step("a", make("a"), {"scale": scale}), Step("b", make("b")), Step("c", make("c"))]


def test_resume_skips_finished_steps(tmp_path: Path) -> None:
    calls: list[str] = []
    with pytest.raises(RuntimeError, match="b interrupted"):
        StepRunner(tmp_path, _steps(calls, fail_at="b")).run()
    assert calls == ["a", "b"]
    calls.clear()
    out = StepRunner(tmp_path, _steps(calls)).run()
    assert calls == ["b", "c"]  # a was finished and is not redone
    assert out == {"a": {"value": 1}, "b": {"value": 2}, "c": {"value": 4}}
    calls.clear()
    StepRunner(tmp_path, _steps(calls)).run()
    assert calls == []


def test_changed_settings_rerun_that_step_and_all_after(tmp_path: Path) -> None:
    calls: list[str] = []
    StepRunner(tmp_path, _steps(calls)).run()
    calls.clear()
    out = StepRunner(tmp_path, _steps(calls, scale=10)).run()
    assert calls == ["a", "b", "c"]
    assert out["c"] == {"value": 40}


def test_duplicate_names_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unique"):
        StepRunner(tmp_path, [Step("a", lambda f, p: {}), Step("a", lambda f, p: {})])


def test_interrupted_step_resumes_in_its_folder_only_under_the_same_settings(tmp_path: Path) -> None:
    found: list[bool] = []  # per attempt of step b: was an earlier attempt's partial output there?
    kill = {"b": True}

    def partial(folder: Path, prev: dict) -> dict:
        found.append((folder / "partial.bin").exists())
        (folder / "partial.bin").write_bytes(b"x")
        if kill.pop("b", False):
            raise RuntimeError("killed")
        return {}

    def steps(scale: int) -> list[Step]:
        return [Step("a", lambda f, p: {}, {"scale": scale}), Step("b", partial)]

    with pytest.raises(RuntimeError, match="killed"):
        StepRunner(tmp_path, steps(1)).run()
    StepRunner(tmp_path, steps(1)).run()  # same settings: the partial output is reused
    assert found == [False, True]
    kill["b"] = True
    with pytest.raises(RuntimeError, match="killed"):
        StepRunner(tmp_path, steps(2)).run()  # upstream settings changed: b starts from an empty folder
    assert found == [False, True, False]


def _diamond(calls: list[str], settings: dict[str, int]) -> list[Step]:
    """a -> b, a -> c: c reads only a."""
    def make(name: str):
        def fn(folder: Path, prev: dict) -> dict:
            calls.append(name)
            return {"seen": sorted(prev)}
        return fn

    return [Step("a", make("a"), {"a": settings["a"]}, after=()),
            Step("b", make("b"), {"b": settings["b"]}, after=("a",)),
            Step("c", make("c"), {"c": settings["c"]}, after=("a",))]


def test_a_step_reruns_only_when_a_step_it_reads_changed(tmp_path: Path) -> None:
    calls: list[str] = []
    out = StepRunner(tmp_path, _diamond(calls, {"a": 1, "b": 1, "c": 1})).run()
    assert out["c"] == {"seen": ["a"]}  # a step gets the outputs it declared, not b's
    calls.clear()
    StepRunner(tmp_path, _diamond(calls, {"a": 1, "b": 2, "c": 1})).run()
    assert calls == ["b"]  # c does not read b
    calls.clear()
    StepRunner(tmp_path, _diamond(calls, {"a": 2, "b": 2, "c": 1})).run()
    assert calls == ["a", "b", "c"]


def test_a_step_whose_upstream_reran_under_the_same_settings_is_redone(tmp_path: Path) -> None:
    calls: list[str] = []
    StepRunner(tmp_path, _diamond(calls, {"a": 1, "b": 1, "c": 1})).run()
    record = json.loads((tmp_path / "steps.json").read_text())
    del record["a"]  # a lost its record (say, its folder was wiped): what was made from it is stale
    (tmp_path / "steps.json").write_text(json.dumps(record))
    calls.clear()
    StepRunner(tmp_path, _diamond(calls, {"a": 1, "b": 1, "c": 1})).run()
    assert calls == ["a", "b", "c"]


def test_records_of_the_one_chain_are_reused_and_rekeyed(tmp_path: Path) -> None:
    """A folder made before steps named what they read (every key chained through all earlier steps)."""
    calls: list[str] = []
    linear = [Step(s.name, s.fn, s.settings) for s in _diamond(calls, {"a": 1, "b": 1, "c": 1})]
    StepRunner(tmp_path, linear).run()
    calls.clear()
    StepRunner(tmp_path, _diamond(calls, {"a": 1, "b": 1, "c": 1})).run()
    assert calls == []  # same settings: nothing is redone
    calls.clear()
    StepRunner(tmp_path, _diamond(calls, {"a": 1, "b": 2, "c": 1})).run()
    assert calls == ["b"]  # and from then on the records are keyed by what each step reads


def test_after_must_name_an_earlier_step(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"step 'a': after=\['b'\]"):
        StepRunner(tmp_path, [Step("a", lambda f, p: {}, after=("b",)), Step("b", lambda f, p: {})])
