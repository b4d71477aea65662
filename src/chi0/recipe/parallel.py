"""Run independent jobs (trainings, simulated trials) in worker processes.

Small models train fastest on one thread each, so on an N-core machine N single-thread
workers beat one N-thread process. Workers are spawned (never forked: MuJoCo/GL and
torch thread pools do not survive a fork) and each pins torch to one thread.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from chi0.utils import progress


def _init_worker(threads: int) -> None:
    import os

    import torch

    torch.set_num_threads(threads)
    # Workers' own bars would interleave on the parent's terminal line; the parent shows one bar over jobs.
    os.environ["CHI0_NO_PROGRESS"] = "1"


def run_parallel(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], *, workers: int = 1,
                 threads: int = 1) -> list[Any]:
    """`[fn(*job) for job in jobs]`, in `workers` processes when more than one; results in job order.

    `fn` must be a module-level function and the jobs picklable. The first failing job's
    exception is raised after the pool shuts down.
    """
    if workers <= 1 or len(jobs) <= 1:
        return [fn(*job) for job in jobs]
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_init_worker,
                             initargs=(threads,)) as pool:
        futures = [pool.submit(fn, *job) for job in jobs]
        with progress(total=len(futures), desc=f"{getattr(fn, '__name__', 'jobs')} ×{min(workers, len(jobs))}",
                      unit="job") as bar:
            for fut in as_completed(futures):
                fut.result()
                bar.update(1)
        return [f.result() for f in futures]
