"""chi0.utils.markdown: the one markdown table writer."""

from __future__ import annotations

import pytest

from chi0.utils.markdown import markdown_table
from chi0.utils.stats import format_pm, se_of, trial_table


def test_table_lines_alignment_and_escaping():
    lines = markdown_table(["name", "n"], [["a|b", 3], ["c", 4.5]], align=["left", "right"])
    assert lines == ["| name | n |", "|---|---:|", "| a\\|b | 3 |", "| c | 4.5 |"]
    assert markdown_table(["x"], []) == ["| x |", "|---|"]


def test_rows_of_another_width_are_refused():
    with pytest.raises(ValueError, match=r"row 1 has 1 cells, the header 2"):
        markdown_table(["a", "b"], [[1, 2], [3]])
    with pytest.raises(ValueError, match="3 alignments for 2 columns"):
        markdown_table(["a", "b"], [], align=["left"] * 3)


def test_trial_table_and_the_one_se_key():
    rows = {"m": {"success_rate": {"mean": 50.0, "se": None}, "throughput": {"mean": 12.0, "se": 1.5},
                  "duration": {"mean": 6.25, "se": 0.5}, "retry_cost": None, "average_score": {"mean": 70.0, "se": 2.0}}}
    assert trial_table(rows, ("model", "buffer"), {"m": ["sync"]}) == [
        "| model | buffer | SR % | throughput /h | duration s | retries | score |", "|---|---|---|---|---|---|---|",
        "| m | sync | 50.0 ± n/a | 12.0 ± 1.5 | 6.2 ± 0.5 | — | 70.0 ± 2.0 |"]
    assert se_of({"mean": 1.0, "se": 0.5}) == 0.5
    assert se_of({"mean": 1.0, "se": None}) != se_of({"mean": 1.0, "se": None})  # NaN: undefined below two values
    assert format_pm({"mean": 1.0}) == "1.0 ± n/a"
