"""Milestone rubrics: named sub-goals with partial credit summing to 100, as in the paper's score table.

A rubric is a JSON file:

    {"name": "task_a", "title": "...", "aliases": ["..."],
     "milestones": {"flatten_garment": 40, "fold_1": 20, "fold_2": 20, "fold_3": 20}}

A trial's score is the sum of the credits of the milestones it reached. Rubrics for the
paper's tasks and for the simulated benchmark ship in `chi0/eval/rubrics/*.json`; custom
rubrics are loaded from any JSON file with `load_rubric`.
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BUILTIN_DIR = Path(__file__).with_name("rubrics")
CREDIT_TOTAL = 100.0
_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Rubric:
    """Milestone name -> credit; credits are positive and sum to 100."""

    name: str
    milestones: dict[str, float]
    title: str = ""
    aliases: tuple[str, ...] = ()
    source: str = ""
    origin: str = field(default="", compare=False)  # file it came from, for error messages

    def __post_init__(self) -> None:
        where = f"rubric {self.name!r}" + (f" ({self.origin})" if self.origin else "")
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"{where}: 'name' must be a non-empty string")
        if not isinstance(self.milestones, Mapping) or not self.milestones:
            raise ValueError(f"{where}: 'milestones' must be a non-empty object of milestone name -> credit")
        for ms, credit in self.milestones.items():
            if not isinstance(ms, str) or not ms.strip():
                raise ValueError(f"{where}: milestone names must be non-empty strings, got {ms!r}")
            if (not isinstance(credit, int | float) or isinstance(credit, bool) or not math.isfinite(credit)
                    or credit <= 0):
                raise ValueError(f"{where}: milestone {ms!r} has credit {credit!r}; expected a number > 0")
        total = float(sum(self.milestones.values()))
        if abs(total - CREDIT_TOTAL) > _TOLERANCE:
            listing = ", ".join(f"{k}={v:g}" for k, v in self.milestones.items())
            raise ValueError(f"{where}: milestone credits sum to {total:g}, expected 100 ({listing})")

    @property
    def names(self) -> tuple[str, ...]:
        return (self.name, *self.aliases)

    def check_milestones(self, milestones: Iterable[str], *, where: str = "") -> None:
        """Raise ValueError naming every milestone this rubric does not know."""
        unknown = [m for m in milestones if m not in self.milestones]
        if unknown:
            prefix = f"{where}: " if where else ""
            raise ValueError(f"{prefix}unknown milestone(s) {unknown} for rubric {self.name!r}; "
                             f"known: {list(self.milestones)}")

    def score(self, milestones: Iterable[str], *, where: str = "") -> float:
        """Score 0–100 of the milestones reached (each counted once)."""
        reached = list(dict.fromkeys(milestones))
        self.check_milestones(reached, where=where)
        return float(sum(self.milestones[m] for m in reached))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "title": self.title, "source": self.source}
        if self.aliases:
            out["aliases"] = list(self.aliases)
        out["milestones"] = dict(self.milestones)
        return out


def _no_duplicate_keys(origin: str):
    def hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in pairs:
            if key in out:
                raise ValueError(f"{origin}: key {key!r} appears twice")
            out[key] = value
        return out

    return hook


def rubric_from_dict(data: Mapping[str, Any], *, origin: str = "") -> Rubric:
    """Build and validate a rubric from parsed JSON; errors name the rubric and milestone."""
    prefix = f"{origin}: " if origin else ""
    if not isinstance(data, Mapping):
        raise ValueError(f"{prefix}a rubric must be a JSON object, got {type(data).__name__}")
    for key in ("name", "milestones"):
        if key not in data:
            raise ValueError(f"{prefix}rubric is missing {key!r}")
    allowed = {"name", "title", "aliases", "source", "milestones"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"{prefix}rubric {data['name']!r}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    aliases = data.get("aliases", [])
    if not isinstance(aliases, list) or not all(isinstance(a, str) and a for a in aliases):
        raise ValueError(f"{prefix}rubric {data['name']!r}: 'aliases' must be a list of task names")
    milestones = data["milestones"]
    if not isinstance(milestones, Mapping):
        raise ValueError(f"{prefix}rubric {data['name']!r}: 'milestones' must be an object name -> credit")
    return Rubric(name=data["name"], milestones=dict(milestones), title=str(data.get("title", "")),
                  aliases=tuple(aliases), source=str(data.get("source", "")), origin=origin)


def load_rubric(path: str | os.PathLike[str]) -> Rubric:
    """Load and validate a rubric JSON file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: rubric file not found") from None
    try:
        data = json.loads(text, object_pairs_hook=_no_duplicate_keys(str(path)))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: rubric is not valid JSON ({exc})") from None
    return rubric_from_dict(data, origin=str(path))


@functools.cache
def builtin_rubrics() -> dict[str, Rubric]:
    """Shipped rubrics by name: the paper's tasks and the simulated benchmark tasks."""
    out: dict[str, Rubric] = {}
    for path in sorted(BUILTIN_DIR.glob("*.json")):
        rubric = load_rubric(path)
        out[rubric.name] = rubric
    return out


class RubricSet:
    """Rubrics resolvable by task name (or alias): the built-ins plus any custom ones, custom first."""

    def __init__(self, custom: Iterable[Rubric] = (), *, include_builtin: bool = True) -> None:
        self._by_task: dict[str, Rubric] = {}
        if include_builtin:
            for rubric in builtin_rubrics().values():
                for name in rubric.names:
                    self._by_task[name] = rubric
        for rubric in custom:  # custom rubrics override built-ins of the same task name
            for name in rubric.names:
                self._by_task[name] = rubric

    @classmethod
    def from_files(cls, paths: Iterable[str | os.PathLike[str]], *, include_builtin: bool = True) -> RubricSet:
        return cls([load_rubric(p) for p in paths], include_builtin=include_builtin)

    def get(self, task: str) -> Rubric | None:
        return self._by_task.get(task)

    def tasks(self) -> list[str]:
        return sorted(self._by_task)


def find_rubric(task: str, extra: Iterable[Rubric] = ()) -> Rubric | None:
    """The rubric for `task` (custom `extra` first, then the built-ins), or None."""
    return RubricSet(extra).get(task)
