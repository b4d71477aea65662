"""Report generation from fixed records: table numbers equal the metrics, charts written, bad input named."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from chi0.eval.metrics import average_score, retry_cost, success_rate, throughput
from chi0.eval.records import TrialRecord, append_records, read_many
from chi0.eval.report import report_from_files, summarise, to_markdown
from chi0.eval.rubrics import builtin_rubrics

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _fixed_records() -> list[TrialRecord]:
    """Two variants on transfer_cube, one on task_a (fixed, hand-written)."""
    tc = "transfer_cube"
    return [
        TrialRecord(tc, "baseline", False, 20.0, 3, ["grasp"]),
        TrialRecord(tc, "baseline", True, 12.0, 1, ["grasp", "lift", "handover", "release"]),
        TrialRecord(tc, "baseline", False, 20.0, 2, []),
        TrialRecord(tc, "chi0", True, 10.0, 0, ["grasp", "lift", "handover", "release"]),
        TrialRecord(tc, "chi0", True, 11.0, 1, ["grasp", "lift", "handover", "release"]),
        TrialRecord(tc, "chi0", False, 20.0, 4, ["grasp", "lift"]),
        TrialRecord(tc, "chi0", True, 9.0, 0, ["grasp", "lift", "handover", "release"]),
        TrialRecord("task_a", "chi0", True, 150.0, 2, ["flatten_garment", "fold_1", "fold_2", "fold_3"],
                    notes="real robot"),
        TrialRecord("task_a", "chi0", False, 180.0, 5, ["flatten_garment"]),
    ]


def test_summary_numbers_equal_the_metric_functions(tmp_path: Path) -> None:
    recs = _fixed_records()
    path = tmp_path / "r.jsonl"
    append_records(path, recs)
    report = summarise(read_many([path]))
    assert report.tasks == ["transfer_cube", "task_a"]
    assert report.variants == {"transfer_cube": ["baseline", "chi0"], "task_a": ["chi0"]}
    g = report.group("transfer_cube", "chi0")
    chi0 = [r for r in recs if r.task == "transfer_cube" and r.variant == "chi0"]
    assert g.n == 4 and g.successes == 3
    assert g.success_rate == success_rate([r.success for r in chi0])
    assert g.throughput == throughput([r.success for r in chi0], [r.duration_s for r in chi0])
    assert g.retry_cost == retry_cost([r.retries for r in chi0])
    credits = builtin_rubrics()["transfer_cube"].milestones
    assert g.average_score == average_score([100, 100, credits["grasp"] + credits["lift"], 100])
    assert g.score_source == "rubric:transfer_cube"
    # Hand check: 3 successes in 50 s of operation = 216 tasks/hour.
    assert g.throughput.mean == pytest.approx(216.0)
    assert report.group("task_a", "chi0").average_score.mean == pytest.approx(70.0)


def test_report_files_hold_the_same_numbers(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    append_records(path, _fixed_records())
    out = tmp_path / "report"
    result = report_from_files([path], out)
    data = json.loads((out / "report.json").read_text())
    assert data["job"] == "eval.report"
    assert data["figures"] == {"transfer_cube": "transfer_cube.png", "task_a": "task_a.png"}
    for name in data["figures"].values():
        png = (out / name).read_bytes()
        assert png.startswith(PNG_MAGIC) and len(png) > 5000
    report = summarise(read_many([path]))
    for group in data["groups"]:
        expected = report.group(group["task"], group["variant"])
        for metric in ("success_rate", "throughput", "retry_cost", "average_score"):
            est = getattr(expected, metric)
            assert group[metric]["mean"] == pytest.approx(est.mean)
            if math.isfinite(est.se):
                assert group[metric]["se"] == pytest.approx(est.se)
    md = (out / "report.md").read_text()
    g = report.group("transfer_cube", "baseline")
    row = next(line for line in md.splitlines() if line.startswith("| baseline |"))
    assert g.success_rate.format(1) in row and g.throughput.format(2) in row
    assert "![transfer_cube](transfer_cube.png)" in md
    assert result["summary"].startswith("eval report: tasks=2, groups=3, trials=9")


def test_variant_order_and_unknown_variants(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    append_records(path, _fixed_records())
    report = summarise(read_many([path]), variants=["chi0", "baseline"])
    assert report.variants["transfer_cube"] == ["chi0", "baseline"]
    md = to_markdown(report)
    assert md.index("| chi0 |") < md.index("| baseline |")
    with pytest.raises(ValueError, match=r"unknown variant\(s\) \['dagger'\]; the records hold \['baseline', 'chi0'\]"):
        summarise(read_many([path]), variants=["dagger"])


def test_unknown_milestone_in_a_record_names_file_line(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    append_records(path, [TrialRecord("transfer_cube", "v", True, 5.0, 0, ["grasp"]),
                          TrialRecord("transfer_cube", "v", True, 5.0, 0, ["grab"])])
    with pytest.raises(ValueError, match=r"r\.jsonl:2: unknown milestone\(s\) \['grab'\] for rubric 'transfer_cube'"):
        report_from_files([path], tmp_path / "out", plots=False)


def test_tasks_without_rubric_use_recorded_scores_or_none(tmp_path: Path) -> None:
    p = tmp_path / "r.jsonl"
    append_records(p, [TrialRecord("lab_task", "v", True, 5.0, 0, [], score=80.0),
                       TrialRecord("lab_task", "v", False, 5.0, 0, [], score=20.0)])
    g = summarise(read_many([p])).group("lab_task", "v")
    assert g.average_score.mean == pytest.approx(50.0) and g.score_source == "recorded"
    q = tmp_path / "q.jsonl"
    append_records(q, [TrialRecord("lab_task", "v", True, 5.0, 0, [])])
    g = summarise(read_many([q])).group("lab_task", "v")
    assert g.average_score is None and g.score_source == "none"
    # the one score rule (chi0.eval.summary): a trial without a score is left out of the score, not counted as 0
    append_records(q, [TrialRecord("lab_task", "v", True, 5.0, 0, [], score=10.0)])
    g = summarise(read_many([q])).group("lab_task", "v")
    assert g.n == 2 and g.average_score.n == 1 and g.average_score.mean == pytest.approx(10.0)
    assert g.score_source == "recorded"


def test_custom_rubric_file_scores_a_custom_task(tmp_path: Path) -> None:
    rubric = tmp_path / "lab.json"
    rubric.write_text(json.dumps({"name": "lab_task", "milestones": {"pick": 30, "place": 70}}))
    p = tmp_path / "r.jsonl"
    append_records(p, [TrialRecord("lab_task", "v", True, 5.0, 0, ["pick", "place"]),
                       TrialRecord("lab_task", "v", False, 5.0, 0, ["pick"])])
    result = report_from_files([p], tmp_path / "out", rubric_files=[rubric], plots=False)
    group = result["groups"][0]
    assert group["average_score"]["mean"] == pytest.approx(65.0)
    assert group["score_source"] == "rubric:lab_task"


def test_empty_record_files_and_no_files_are_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty.jsonl"
    empty.write_text("\n")
    with pytest.raises(ValueError, match="no trial records"):
        report_from_files([empty], tmp_path / "out")
    with pytest.raises(ValueError, match="no record files"):
        report_from_files([], tmp_path / "out")


def test_report_and_recipe_summaries_are_one_summariser(tmp_path: Path) -> None:
    """`chi0 eval report`'s group and the recipe's `summarise_records` give the same figures for the same
    trials (no rubric: recorded scores, the unscored trial left out of the score)."""
    from chi0.eval.summary import summarise_records

    p = tmp_path / "r.jsonl"
    append_records(p, [TrialRecord("lab_task", "v", i % 2 == 0, 4.0 + i, i % 3, [], score=None if i == 2 else 10.0 * i)
                       for i in range(5)])
    g = summarise(read_many([p])).group("lab_task", "v").to_dict()
    s = summarise_records(p)
    for name in ("success_rate", "throughput", "retry_cost", "average_score"):
        assert g[name] == s[name], name
    assert s["average_score"]["n"] == 4 and s["trials"] == g["n"] == 5
