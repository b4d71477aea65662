"""A resumable sequence of named steps over one work folder.

Each finished step records its outputs in `<work>/steps.json`; a re-run skips
steps already finished with the same settings and resumes at the first one that
is not, so an interrupted 20-minute recipe does not start over. The record is
written atomically after every step, so a crash loses at most the step in flight.

A step's key chains its own settings with the keys of the steps it reads (`Step.after`;
by default the step just before it, which makes the steps one chain). A step whose key is
unchanged and none of whose upstream steps re-ran is reused; so a step that reads only the
demonstrations is not redone when the settings of an unrelated evaluation change. A step
interrupted mid-way is resumed in its folder (its partial outputs, e.g. a dataset already
collected, are reused) only when its key is unchanged; when settings changed here or
upstream, its folder is emptied first, so nothing made under other settings is ever reused.

Records written before steps named what they read carry the key of the one chain through
every earlier step; such a record still counts while that chain's key holds, and is
rewritten to the step's own key then, so an old run folder resumes without redoing work.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chi0.utils import get_logger, read_json, write_json

log = get_logger(__name__)

MARKER = ".chi0-step"  # in a step folder: the key of the settings its contents were made with
StepFn = Callable[[Path, dict[str, Any]], dict[str, Any]]
"""A step gets its own folder and the outputs of all earlier steps; returns its outputs (JSON-able)."""


@dataclass
class Step:
    name: str
    fn: StepFn
    settings: dict[str, Any] = field(default_factory=dict)
    after: tuple[str, ...] | None = None
    """The earlier steps whose outputs this one reads (it gets theirs and their own upstream steps');
    None: the step just before it."""

    def fingerprint(self) -> str:
        blob = json.dumps(self.settings, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _key(upstream: str, fingerprint: str) -> str:
    return hashlib.sha256(f"{upstream}:{fingerprint}".encode()).hexdigest()[:16]


class StepRunner:
    """Runs steps in order inside `work`, skipping those already finished."""

    def __init__(self, work: str | Path, steps: list[Step]) -> None:
        names = [s.name for s in steps]
        if len(set(names)) != len(names):
            raise ValueError(f"step names must be unique, got {names}")
        self.work = Path(work)
        self.steps = steps
        self.after: dict[str, tuple[str, ...]] = {}
        self.upstream: dict[str, set[str]] = {}  # every step a step's outputs depend on
        for i, step in enumerate(steps):
            after = step.after if step.after is not None else tuple(names[i - 1:i])
            unknown = [a for a in after if a not in names[:i]]
            if unknown:
                raise ValueError(f"step {step.name!r}: after={list(after)} names {unknown}, "
                                 f"which is not a step before it ({names[:i]})")
            self.after[step.name] = after
            self.upstream[step.name] = set(after).union(*(self.upstream[a] for a in after))
        self.record_path = self.work / "steps.json"

    def _load(self) -> dict[str, Any]:
        if not self.record_path.exists():
            return {}
        record = read_json(self.record_path)
        if not isinstance(record, dict):
            raise ValueError(f"{self.record_path}: expected a JSON object of finished steps")
        return record

    def run(self, on_step: Callable[[int, int, str, bool], None] | None = None,
            on_done: Callable[[str, float | None], None] | None = None) -> dict[str, dict[str, Any]]:
        """Run every step; return each step's outputs. `on_step(i, n, name, skipped)` reports a step
        starting (or reused); `on_done(name, seconds)` one finished (seconds None: reused)."""
        self.work.mkdir(parents=True, exist_ok=True)
        record = self._load()
        outputs: dict[str, dict[str, Any]] = {}
        for i, (step, key, reuse) in enumerate(self._plan(record)):
            upstream = self.upstream[step.name]
            if reuse:
                done = record[step.name]
                if done["fingerprint"] != key:  # an old record: from now on under the step's own key
                    done["fingerprint"] = key
                    self._mark(step.name, key)
                    write_json(self.record_path, record)
                outputs[step.name] = done["outputs"]
                if on_step:
                    on_step(i, len(self.steps), step.name, True)
                if on_done:
                    on_done(step.name, None)
                continue
            step_dir = self.work / step.name
            marker = step_dir / MARKER
            if step_dir.exists() and (not marker.is_file() or marker.read_text().strip() != key):
                log.info("step %s: settings differ from those of %s; starting it afresh", step.name, step_dir)
                shutil.rmtree(step_dir)
            step_dir.mkdir(parents=True, exist_ok=True)
            marker.write_text(key + "\n")
            for later in self.steps[i + 1:]:  # made from this step's old outputs: no longer valid
                if step.name in self.upstream[later.name]:
                    record.pop(later.name, None)
            if on_step:
                on_step(i, len(self.steps), step.name, False)
            start = time.perf_counter()
            result = step.fn(step_dir, {a: outputs[a] for a in outputs if a in upstream})
            elapsed = time.perf_counter() - start
            outputs[step.name] = result
            record[step.name] = {"fingerprint": key, "seconds": elapsed, "outputs": result}
            write_json(self.record_path, record)
            log.info("step %s finished in %.1fs", step.name, elapsed)
            if on_done:
                on_done(step.name, elapsed)
        return outputs

    def _plan(self, record: dict[str, Any]) -> list[tuple[Step, str, bool]]:
        """(step, key, reused) for every step: reused when its record holds its key (or the old one-chain
        key) and no step it reads is computed in this run."""
        plan: list[tuple[Step, str, bool]] = []
        keys: dict[str, str] = {}
        ran: set[str] = set()
        chain = ""  # the key of the one chain of the records made before steps named what they read
        for step in self.steps:
            fingerprint = step.fingerprint()
            chain = _key(chain, fingerprint)
            key = keys[step.name] = _key(":".join(keys[a] for a in self.after[step.name]), fingerprint)
            done = record.get(step.name)
            reuse = not (self.upstream[step.name] & ran) and done is not None and done.get("fingerprint") in (key, chain)
            if not reuse:
                ran.add(step.name)
            plan.append((step, key, reuse))
        return plan

    def reused_outputs(self) -> dict[str, dict[str, Any]]:
        """The recorded outputs of the steps a `run()` now would reuse."""
        record = self._load()
        return {step.name: record[step.name]["outputs"] for step, _, reuse in self._plan(record) if reuse}

    def _mark(self, name: str, key: str) -> None:
        step_dir = self.work / name
        if step_dir.is_dir():
            (step_dir / MARKER).write_text(key + "\n")

    def seconds(self) -> dict[str, float]:
        return {name: float(v.get("seconds", 0.0)) for name, v in self._load().items()}
