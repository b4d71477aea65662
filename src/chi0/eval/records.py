"""Trial records: one JSON line per evaluation trial, from a real robot or the simulator.

A JSONL file is the one format both sources write, so an operator with a clipboard and
`chi0 eval log`, a lab script and `chi0 eval sim` all feed the same report.

Crash safety: `append_record` takes an exclusive lock, writes the whole line with one
`write` on an `O_APPEND` descriptor and fsyncs it. A crash can at worst leave a final line
without its newline (a torn write); `read_records` skips such a tail with a warning, and the
next `append_record` cuts it off before appending (or, if that last line is a complete record
without its newline, as hand-edited files often end, adds the newline), so a torn write never
breaks reading and never glues itself to the next record.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from chi0.eval.rubrics import find_rubric
from chi0.utils import get_logger

log = get_logger(__name__)

REQUIRED_FIELDS = ("task", "variant", "success", "duration_s", "retries", "milestones")
OPTIONAL_FIELDS = ("notes", "seed", "score", "end_reason", "extra")
ALL_FIELDS = REQUIRED_FIELDS + OPTIONAL_FIELDS


@dataclass
class TrialRecord:
    """One trial.

    `duration_s` is the operating time the trial took in seconds (start to success, failure
    or time-out), the denominator of throughput. `retries` counts action retries (a grasp
    attempted again after a drop or a miss). `milestones` are the rubric milestones reached.
    `score` (0–100) is optional: it is used only for tasks that have no rubric. `end_reason`
    (optional) says how the trial ended: "success", "time_limit", or why it was ended early because
    it could no longer succeed ("object_off_table", "towel_on_floor", "no_progress", ...; simulated
    trials always record it, docs/eval.md "Early ends"). `extra` holds any further JSON-able facts
    (buffer, latency, checkpoint, ...).
    """

    task: str
    variant: str
    success: bool
    duration_s: float
    retries: int = 0
    milestones: list[str] = field(default_factory=list)
    notes: str = ""
    seed: int | None = None
    score: float | None = None
    end_reason: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        problems = _problems(asdict(self))
        if problems:
            raise ValueError(f"invalid trial record: {'; '.join(problems)}")
        self.retries = int(self.retries)
        self.duration_s = float(self.duration_s)
        self.milestones = list(self.milestones)
        if self.score is not None:
            self.score = float(self.score)

    def to_json(self) -> str:
        """The record as one JSON line (no newline); optional fields left out when unset."""
        data = asdict(self)
        for key in ("seed", "score", "end_reason"):
            if data[key] is None:
                del data[key]
        if not data["extra"]:
            del data["extra"]
        return json.dumps(data, ensure_ascii=False, separators=(", ", ": "))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrialRecord:
        """Build a record from parsed JSON; raises ValueError listing every bad or missing field."""
        if not isinstance(data, Mapping):
            raise ValueError(f"expected a JSON object, got {type(data).__name__}")
        problems = [f"missing field {key!r}" for key in REQUIRED_FIELDS if key not in data]
        unknown = sorted(set(data) - set(ALL_FIELDS))
        if unknown:
            problems.append(f"unknown field(s) {unknown} (allowed: {list(ALL_FIELDS)}; put custom facts in 'extra')")
        if problems:
            raise ValueError("; ".join(problems))
        values = {key: data[key] for key in ALL_FIELDS if key in data}
        if values.get("notes") is None:
            values.pop("notes", None)
        if values.get("extra") is None:
            values.pop("extra", None)
        problems = _problems({**_OPTIONAL_DEFAULTS, **values})
        if problems:
            raise ValueError("; ".join(problems))
        return cls(**values)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _problems(d: dict[str, Any]) -> list[str]:
    """Every way the field values of a record are wrong, each naming the field."""
    out = []
    for key in ("task", "variant"):
        if not isinstance(d[key], str) or not d[key].strip():
            out.append(f"field {key!r} must be a non-empty string, got {d[key]!r}")
    if not isinstance(d["success"], bool):
        out.append(f"field 'success' must be true or false, got {d['success']!r}")
    if not _is_number(d["duration_s"]) or d["duration_s"] < 0:
        out.append(f"field 'duration_s' must be a finite number of seconds >= 0, got {d['duration_s']!r}")
    retries = d["retries"]
    if isinstance(retries, float) and retries.is_integer():
        retries = int(retries)
    if not _is_int(retries) or retries < 0:
        out.append(f"field 'retries' must be an integer >= 0, got {d['retries']!r}")
    ms = d["milestones"]
    if not isinstance(ms, list | tuple) or not all(isinstance(m, str) and m for m in ms):
        out.append(f"field 'milestones' must be a list of milestone names, got {ms!r}")
    elif len(set(ms)) != len(ms):
        out.append(f"field 'milestones' lists a milestone twice: {list(ms)!r}")
    if not isinstance(d["notes"], str):
        out.append(f"field 'notes' must be a string, got {d['notes']!r}")
    if d["seed"] is not None and not _is_int(d["seed"]):
        out.append(f"field 'seed' must be an integer or null, got {d['seed']!r}")
    if d["score"] is not None and (not _is_number(d["score"]) or not 0 <= d["score"] <= 100):
        out.append(f"field 'score' must be a number in [0, 100] or null, got {d['score']!r}")
    if d["end_reason"] is not None and (not isinstance(d["end_reason"], str) or not d["end_reason"].strip()):
        out.append(f"field 'end_reason' must be a non-empty string or null, got {d['end_reason']!r}")
    if not isinstance(d["extra"], dict):
        out.append(f"field 'extra' must be a JSON object, got {d['extra']!r}")
    return out


# Values of the optional fields when a JSON line leaves them out.
_OPTIONAL_DEFAULTS: dict[str, Any] = {"notes": "", "seed": None, "score": None, "end_reason": None, "extra": {}}


def _repair_tail(fd: int) -> None:
    """Make the file end with a newline before appending.

    A final line without a newline is either a complete record (a hand-edited file) — then it
    gets its newline — or a torn write from a crash — then it is cut off, since that record
    was never completely logged.
    """
    size = os.fstat(fd).st_size
    if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
        return
    pos, cut = size, 0
    while pos > 0:  # walk back in blocks to the last newline
        start = max(0, pos - 4096)
        idx = os.pread(fd, pos - start, start).rfind(b"\n")
        if idx >= 0:
            cut = start + idx + 1
            break
        pos = start
    tail = os.pread(fd, size - cut, cut)
    try:
        json.loads(tail.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        log.warning("trial records: cutting a torn final line (%d bytes) left by an interrupted write",
                    size - cut)
        os.ftruncate(fd, cut)
    else:
        os.write(fd, b"\n")


def append_records(path: str | os.PathLike[str], records: Iterable[TrialRecord]) -> Path:
    """Append records to a JSONL file, safe against crashes and against concurrent writers."""
    path = Path(path)
    payload = "".join(r.to_json() + "\n" for r in records).encode("utf-8")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        _repair_tail(fd)
        view = memoryview(payload)
        while view:  # one write in practice; loop only for the rare short write
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    finally:
        os.close(fd)  # also releases the lock
    return path


def append_record(path: str | os.PathLike[str], record: TrialRecord) -> Path:
    """Append one record (see `append_records`)."""
    return append_records(path, [record])


def log_trial(path: str | os.PathLike[str], *, task: str, variant: str, success: bool, duration_s: float,
              retries: int = 0, milestones: Iterable[str] = (), notes: str = "", seed: int | None = None,
              score: float | None = None, extra: dict[str, Any] | None = None,
              check_rubric: bool = True) -> TrialRecord:
    """Log one trial from a script: validate it (and its milestones against the task's rubric, if one is
    known) and append it to `path`. Returns the record written."""
    record = TrialRecord(task=task, variant=variant, success=success, duration_s=float(duration_s),
                         retries=retries, milestones=list(milestones), notes=notes, seed=seed, score=score,
                         extra=dict(extra or {}))
    if check_rubric:
        rubric = find_rubric(task)
        if rubric is not None:
            rubric.check_milestones(record.milestones, where=f"trial for task {task!r}")
    append_record(path, record)
    return record


def read_records(path: str | os.PathLike[str]) -> list[TrialRecord]:
    """Read every record of a JSONL file. Errors name `file:line` and the bad or missing field.

    Blank lines are skipped; a final line without a newline that does not parse (a torn write
    from a crash) is skipped with a warning.
    """
    return [rec for _, rec in read_numbered(path)]


def read_numbered(path: str | os.PathLike[str]) -> list[tuple[str, TrialRecord]]:
    """Like `read_records`, each record paired with its origin `file:line` for later error messages."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: trial record file not found") from None
    lines = raw.split(b"\n")
    torn_tail = raw != b"" and not raw.endswith(b"\n")
    out: list[tuple[str, TrialRecord]] = []
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            data = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            if lineno == len(lines) and torn_tail:
                log.warning("%s:%d: skipping a torn final line (interrupted write)", path, lineno)
                continue
            raise ValueError(f"{path}:{lineno}: not a valid JSON line ({exc})") from None
        try:
            out.append((f"{path}:{lineno}", TrialRecord.from_dict(data)))
        except ValueError as exc:
            raise ValueError(f"{path}:{lineno}: {exc}") from None
    return out


def read_many(paths: Iterable[str | os.PathLike[str]]) -> list[tuple[str, TrialRecord]]:
    """Read several record files, in order; each record paired with its `file:line` origin."""
    out: list[tuple[str, TrialRecord]] = []
    for p in paths:
        out.extend(read_numbered(p))
    return out
