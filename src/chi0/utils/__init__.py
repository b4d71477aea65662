"""Helpers every layer uses: atomic writes, JSON results, progress, logging.

They live below every other layer so any layer may import them without cycles.
"""

from chi0.utils.atomic import (
    atomic_dir,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    make_temp_dir,
    recover_interrupted,
    refuse_output_over_inputs,
)
from chi0.utils.log import get_logger, setup_logging
from chi0.utils.progress import progress
from chi0.utils.results import read_json, summary_line, write_json, write_result

__all__ = [
    "atomic_dir",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "get_logger",
    "make_temp_dir",
    "progress",
    "read_json",
    "recover_interrupted",
    "refuse_output_over_inputs",
    "setup_logging",
    "summary_line",
    "write_json",
    "write_result",
]
