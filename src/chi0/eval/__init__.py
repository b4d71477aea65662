"""Evaluation protocol of the χ0 paper: trial records, metrics (mean ± SE), milestone rubrics, reports.

The same JSONL trial records come from real-robot operators (`chi0 eval log`, `log_trial`) and
from the simulator (`chi0 eval sim`, `run_sim_trials`, batched by `chi0.deploy.episode.run_lockstep`); `chi0 eval report` turns them into the
paper's table and figures: success rate, throughput, retry cost and average score per variant.
"""

from chi0.eval.metrics import (
    METRICS,
    Estimate,
    average_score,
    mean_se,
    retry_cost,
    success_rate,
    throughput,
)
from chi0.eval.records import (
    TrialRecord,
    append_record,
    append_records,
    log_trial,
    read_many,
    read_numbered,
    read_records,
)
from chi0.eval.report import GroupSummary, Report, report_from_files, summarise, to_markdown, write_report
from chi0.eval.rubrics import Rubric, RubricSet, builtin_rubrics, find_rubric, load_rubric, rubric_from_dict

__all__ = [
    "METRICS",
    "Estimate",
    "GroupSummary",
    "Report",
    "Rubric",
    "RubricSet",
    "TrialRecord",
    "append_record",
    "append_records",
    "average_score",
    "builtin_rubrics",
    "find_rubric",
    "load_rubric",
    "log_trial",
    "mean_se",
    "read_many",
    "read_numbered",
    "read_records",
    "report_from_files",
    "retry_cost",
    "rubric_from_dict",
    "success_rate",
    "summarise",
    "throughput",
    "to_markdown",
    "write_report",
]
