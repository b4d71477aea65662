"""`chi0 eval` commands through the real entry point."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from chi0.cli.main import main
from chi0.eval.records import read_records


def test_log_then_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "trials.jsonl"
    common = ["eval", "log", "--records", str(rec), "--task", "task_b_shirt"]
    assert main([*common, "--variant", "baseline", "--success", "no", "--duration", "180",
                 "--retries", "3", "--milestone", "retrieve_from_basket", "--notes", "dropped"]) == 0
    assert "score=30" in capsys.readouterr().out
    assert main([*common, "--variant", "chi0", "--success", "yes", "--duration", "90",
                 "--milestone", "retrieve_from_basket,flatten", "--milestone", "pull_to_right_table",
                 "--extra", '{"operator": "ana"}']) == 0
    assert "score=100" in capsys.readouterr().out
    records = read_records(rec)
    assert [r.variant for r in records] == ["baseline", "chi0"]
    assert records[1].milestones == ["retrieve_from_basket", "flatten", "pull_to_right_table"]
    assert records[1].extra == {"operator": "ana"} and records[0].notes == "dropped"

    out = tmp_path / "rep"
    assert main(["eval", "report", str(rec), "--out", str(out), "--variants", "chi0,baseline"]) == 0
    assert capsys.readouterr().out.startswith("eval report: tasks=1, groups=2, trials=2")
    data = json.loads((out / "report.json").read_text())
    assert [g["variant"] for g in data["groups"]] == ["chi0", "baseline"]
    assert data["groups"][0]["throughput"]["mean"] == pytest.approx(40.0)  # 1 success in 90 s
    assert (out / "task_b_shirt.png").is_file() and (out / "report.md").is_file()


def test_bad_input_gives_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "trials.jsonl"
    code = main(["eval", "log", "--records", str(rec), "--task", "task_a", "--variant", "v", "--success", "yes",
                 "--duration", "10", "--milestone", "fold_7"])
    assert code == 1
    err = capsys.readouterr().err
    assert "unknown milestone(s) ['fold_7'] for rubric 'task_a'" in err and not rec.exists()
    rec.write_text('{"task": "task_a"}\n')
    assert main(["eval", "report", str(rec), "--out", str(tmp_path / "o")]) == 1
    assert f"{rec}:1: missing field 'variant'" in capsys.readouterr().err


def test_rubrics_listing_and_validation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "rubrics"]) == 0
    out = capsys.readouterr().out
    assert "task_c:" in out and "insert_hanger_into_sleeve" in out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "bad", "milestones": {"a": 10}}))
    assert main(["eval", "rubrics", str(bad)]) == 1
    assert "rubric 'bad'" in capsys.readouterr().err
