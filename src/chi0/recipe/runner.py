"""A resumable sequence of named steps over one work folder.

Each finished step records its outputs in `<work>/steps.json`; a re-run skips
steps already finished with the same settings and resumes at the first one that
is not, so an interrupted 20-minute recipe does not start over. The record is
written atomically after every step, so a crash loses at most the step in flight.

A step's key chains its own settings with the keys of every step before it. A step
interrupted mid-way is resumed in its folder (its partial outputs, e.g. a dataset
already collected, are reused) only when its key is unchanged; when settings changed
here or upstream, its folder is emptied first, so nothing made under other settings
is ever reused.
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

    def fingerprint(self) -> str:
        blob = json.dumps(self.settings, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


class StepRunner:
    """Runs steps in order inside `work`, skipping those already finished."""

    def __init__(self, work: str | Path, steps: list[Step]) -> None:
        names = [s.name for s in steps]
        if len(set(names)) != len(names):
            raise ValueError(f"step names must be unique, got {names}")
        self.work = Path(work)
        self.steps = steps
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
        invalidated = False
        chain = ""
        for i, step in enumerate(self.steps):
            key = chain = hashlib.sha256(f"{chain}:{step.fingerprint()}".encode()).hexdigest()[:16]
            done = record.get(step.name)
            fresh = (not invalidated and done is not None and done.get("fingerprint") == key)
            if fresh:
                outputs[step.name] = done["outputs"]
                if on_step:
                    on_step(i, len(self.steps), step.name, True)
                if on_done:
                    on_done(step.name, None)
                continue
            invalidated = True  # later steps depend on this one: recompute them too
            step_dir = self.work / step.name
            marker = step_dir / MARKER
            if step_dir.exists() and (not marker.is_file() or marker.read_text().strip() != key):
                log.info("step %s: settings differ from those of %s; starting it afresh", step.name, step_dir)
                shutil.rmtree(step_dir)
            step_dir.mkdir(parents=True, exist_ok=True)
            marker.write_text(key + "\n")
            if on_step:
                on_step(i, len(self.steps), step.name, False)
            start = time.perf_counter()
            result = step.fn(step_dir, dict(outputs))
            elapsed = time.perf_counter() - start
            outputs[step.name] = result
            record[step.name] = {"fingerprint": key, "seconds": elapsed, "outputs": result}
            for later in self.steps[i + 1:]:
                record.pop(later.name, None)
            write_json(self.record_path, record)
            log.info("step %s finished in %.1fs", step.name, elapsed)
            if on_done:
                on_done(step.name, elapsed)
        return outputs

    def seconds(self) -> dict[str, float]:
        return {name: float(v.get("seconds", 0.0)) for name, v in self._load().items()}
