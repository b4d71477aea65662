"""Trial records: round trip, validation with file:line, crash safety of appends, the logging API."""

from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path

import pytest

from chi0.eval.records import TrialRecord, append_record, append_records, log_trial, read_many, read_records


def _rec(**kw) -> TrialRecord:
    base = {"task": "task_a", "variant": "chi0", "success": True, "duration_s": 95.5, "retries": 1,
            "milestones": ["flatten_garment", "fold_1"]}
    base.update(kw)
    return TrialRecord(**base)


def test_round_trip_keeps_every_field(tmp_path: Path) -> None:
    path = tmp_path / "trials.jsonl"
    a = _rec(notes="cloth slipped once", seed=7, score=60.0, extra={"operator": "ana"})
    b = _rec(variant="baseline", success=False, retries=0, milestones=[])
    append_record(path, a)
    append_records(path, [b])
    assert read_records(path) == [a, b]
    lines = path.read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["notes"] == "cloth slipped once"
    assert "seed" not in json.loads(lines[1])  # unset optionals stay out of the line


def test_reader_names_file_line_and_field(tmp_path: Path) -> None:
    path = tmp_path / "bad.jsonl"
    good = _rec().to_json()
    missing = json.dumps({"task": "task_a", "variant": "v", "success": True, "retries": 0, "milestones": []})
    path.write_text(good + "\n\n" + missing + "\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:3: missing field 'duration_s'"):
        read_records(path)

    path.write_text(good + "\n" + good.replace('"success": true', '"success": "yes"') + "\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:2: field 'success' must be true or false"):
        read_records(path)

    path.write_text(good.replace('"retries": 1', '"retries": -1, "sucess": true') + "\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:1: .*unknown field\(s\) \['sucess'\]"):
        read_records(path)

    path.write_text("{not json\n" + good + "\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:1: not a valid JSON line"):
        read_records(path)

    with pytest.raises(FileNotFoundError, match="nope.jsonl"):
        read_records(tmp_path / "nope.jsonl")


def test_validation_in_python_api() -> None:
    with pytest.raises(ValueError, match="duration_s"):
        _rec(duration_s=-1.0)
    with pytest.raises(ValueError, match="twice"):
        _rec(milestones=["fold_1", "fold_1"])
    with pytest.raises(ValueError, match="score"):
        _rec(score=101.0)


def test_torn_final_line_is_skipped_then_repaired_on_append(tmp_path: Path) -> None:
    path = tmp_path / "trials.jsonl"
    a, b = _rec(seed=1), _rec(seed=2)
    append_record(path, a)
    with path.open("ab") as fh:  # a crash in the middle of writing a line
        fh.write(b.to_json().encode()[:25])
    assert read_records(path) == [a]
    append_record(path, b)
    assert read_records(path) == [a, b]
    assert path.read_text().count("\n") == 2


def test_hand_edited_final_line_without_newline_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "trials.jsonl"
    a, b = _rec(seed=1), _rec(seed=2)
    path.write_text(a.to_json())  # editors often drop the final newline
    assert read_records(path) == [a]
    append_record(path, b)
    assert read_records(path) == [a, b]


def _append_many(path: str, worker: int) -> None:
    for i in range(25):
        append_record(path, _rec(seed=worker * 1000 + i, notes="x" * 500))


def test_concurrent_appends_never_interleave(tmp_path: Path) -> None:
    path = tmp_path / "trials.jsonl"
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_append_many, args=(str(path), w)) for w in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    seeds = sorted(r.seed for r in read_records(path))
    assert seeds == sorted(w * 1000 + i for w in range(3) for i in range(25))


def test_log_trial_checks_milestones_against_the_rubric(tmp_path: Path) -> None:
    path = tmp_path / "trials.jsonl"
    rec = log_trial(path, task="task_c", variant="chi0", success=True, duration_s=120,
                    milestones=["grasp_collar", "grasp_hanger"], retries=2)
    assert read_records(path) == [rec]
    with pytest.raises(ValueError, match=r"unknown milestone\(s\) \['fold_9'\] for rubric 'task_c'"):
        log_trial(path, task="task_c", variant="chi0", success=False, duration_s=180, milestones=["fold_9"])
    assert len(read_records(path)) == 1  # nothing appended on error
    # Tasks without a rubric accept any milestone names.
    log_trial(path, task="my_task", variant="v", success=True, duration_s=10, milestones=["anything"])
    assert len(read_records(path)) == 2


def test_read_many_keeps_origins(tmp_path: Path) -> None:
    p1, p2 = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    append_records(p1, [_rec(seed=1), _rec(seed=2)])
    p2.write_text("\n" + _rec(seed=3).to_json() + "\n")
    items = read_many([p1, p2])
    assert [o for o, _ in items] == [f"{p1}:1", f"{p1}:2", f"{p2}:2"]
    assert [r.seed for _, r in items] == [1, 2, 3]
