"""Run the recipe's independent jobs (trainings, simulated trial shards) on the chosen backend.

Small models train fastest on one thread each, so on an N-core machine N single-thread
workers beat one N-thread process. The backends themselves (local process pool, Ray) live in
`chi0.utils.backend`; this module keeps the recipe's one call.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from chi0.utils.backend import TaskOutcome, make_backend, values


def fan_out(cfg: Any) -> dict[str, Any]:
    """Where a `RecipeConfig`'s independent jobs run: worker count, threads, backend, address."""
    return {"workers": cfg.workers, "threads": cfg.threads, "backend": cfg.backend, "address": cfg.address}


def run_tasks(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], *, workers: int = 1, threads: int = 1,
              backend: str = "local", address: str | None = None, retries: int = 0) -> list[TaskOutcome]:
    """One `TaskOutcome` per job, in job order (failed tasks are reported, not raised)."""
    if not jobs:
        return []
    return make_backend(backend, address=address, workers=workers, threads=threads).run(fn, jobs, retries=retries)


def run_parallel(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], *, workers: int = 1,
                 threads: int = 1, backend: str = "local", address: str | None = None) -> list[Any]:
    """`[fn(*job) for job in jobs]` on `backend`; results in job order.

    `fn` must be a module-level function and the jobs picklable. The first failing job's
    exception is raised after every job finished.
    """
    return values(run_tasks(fn, jobs, workers=workers, threads=threads, backend=backend, address=address))
