"""A job for the run_parallel test: it shows its own progress bar (which must not reach the terminal)."""

from chi0.utils import progress


def counted_job(n: int) -> int:
    total = 0
    for i in progress(range(n), desc="inner-worker-bar"):
        total += i
    return total
