"""One task interface, two backends: run independent jobs (trainings, merges, trial shards) locally or on Ray.

A *task* is `fn(*job)` with `fn` a module-level function and `job` a picklable tuple; it must be
a pure function of its arguments (seeds included), so where it runs cannot change its result.

- `local` (default): a spawned process pool (never forked: MuJoCo/GL and torch thread pools do
  not survive a fork), each worker pinned to `threads` torch threads; one worker runs in-process.
- `ray`: the same tasks as Ray remote functions, on a local Ray instance or the cluster at
  `address` (`pip install 'chi0[ray]'`; every node needs chi0 installed in the same version).

Failures: `run_tasks(..., retries=1)` retries a failed task once — a crashed worker process
included — and then reports it as a failed `TaskOutcome` with the reason, never dropping it.
On the local pool a crash breaks the whole pool, so the retry runs each unfinished task alone
in a fresh process: a task that crashes again cannot take innocent ones down with it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Protocol

from chi0.utils.progress import progress

BACKENDS = ("local", "ray")
CONNECT_TIMEOUT_S = 10.0


@dataclass
class TaskOutcome:
    """What became of one task: its value, or the error that ended its last attempt."""

    ok: bool
    value: Any = None
    error: str | None = None
    exception: BaseException | None = None
    attempts: int = 1


class Backend(Protocol):
    name: str

    def run(self, fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], *, retries: int = 0
            ) -> list[TaskOutcome]:
        """Run every job; one outcome per job, in job order."""
        ...


def _init_worker(threads: int) -> None:
    import torch  # here, not at module level: chi0.utils stays importable without loading torch

    os.environ.setdefault("MUJOCO_GL", "egl")
    # Workers' own bars would interleave on the parent's terminal line; the parent shows one bar over jobs.
    os.environ["CHI0_NO_PROGRESS"] = "1"
    # Tasks already fill the cores: jobs inside one (e.g. batched trials) must not fan out again.
    os.environ["CHI0_TASK_WORKER"] = "1"
    torch.set_num_threads(threads)


def _describe(exc: BaseException) -> str:
    if isinstance(exc, BrokenProcessPool):
        return "worker process died (crash or killed) while running this task"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def _progress_over(futures: list[Any], fn: Callable[..., Any], workers: int) -> None:
    """One bar over the jobs as they finish (in any order); their results are read afterwards."""
    with progress(total=len(futures), desc=f"{getattr(fn, '__name__', 'jobs')} ×{workers}", unit="job") as bar:
        for _ in as_completed(futures):
            bar.update(1)


def _call_in_process(fn: Callable[..., Any], job: tuple[Any, ...]) -> TaskOutcome:
    try:
        return TaskOutcome(True, fn(*job))
    except Exception as exc:
        return TaskOutcome(False, error=_describe(exc), exception=exc)


@dataclass
class LocalBackend:
    """A spawned process pool of `workers` processes with `threads` torch threads each."""

    workers: int = 1
    threads: int = 1
    name: str = "local"

    def _pool(self, n: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                   initargs=(self.threads,))

    def run(self, fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], *, retries: int = 0
            ) -> list[TaskOutcome]:
        jobs = list(jobs)
        if self.workers <= 1 or len(jobs) <= 1:
            outcomes = []
            for job in jobs:
                out = _call_in_process(fn, job)
                for attempt in range(retries):
                    if out.ok:
                        break
                    out = _call_in_process(fn, job)
                    out.attempts = attempt + 2
                outcomes.append(out)
            return outcomes
        outcomes = self._round(fn, jobs, list(range(len(jobs))), self.workers)
        for attempt in range(retries):
            failed = [i for i, o in enumerate(outcomes) if not o.ok]
            if not failed:
                break
            # alone in a fresh process each: a task that crashes again takes no other task with it
            again = self._round(fn, jobs, failed, 1, isolated=True)
            for i, o in zip(failed, again):
                o.attempts = attempt + 2
                outcomes[i] = o
        return outcomes

    def _round(self, fn: Callable[..., Any], jobs: list[tuple[Any, ...]], which: list[int], workers: int,
               isolated: bool = False) -> list[TaskOutcome]:
        if isolated:
            results: list[TaskOutcome] = []
            for start in range(0, len(which), self.workers):
                batch = which[start:start + self.workers]
                pools = [self._pool(1) for _ in batch]
                try:
                    futures = [p.submit(fn, *jobs[i]) for p, i in zip(pools, batch)]
                    results += [self._collect(f) for f in futures]
                finally:
                    for p in pools:
                        p.shutdown(cancel_futures=True)
            return results
        with self._pool(min(workers, len(which))) as pool:
            futures = [pool.submit(fn, *jobs[i]) for i in which]
            _progress_over(futures, fn, min(workers, len(which)))
            return [self._collect(f) for f in futures]

    @staticmethod
    def _collect(future: Any) -> TaskOutcome:
        try:
            return TaskOutcome(True, future.result())
        except Exception as exc:
            return TaskOutcome(False, error=_describe(exc), exception=exc)


def _ray_call(fn: Callable[..., Any], threads: int, job: tuple[Any, ...]) -> Any:
    """Runs on a Ray worker: the same thread pinning as the local pool, then the task."""
    _init_worker(threads)
    return fn(*job)


def check_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Fail fast, naming `address`, when nothing answers there (Ray itself would wait much longer)."""
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"--address {address!r}: expected HOST:PORT (or ray://HOST:PORT)")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ConnectionError(f"--address {address}: no Ray cluster answers there ({exc}); "
                              "check the head node's address and port (ray start --head --port PORT)") from None


@dataclass
class RayBackend:
    """Ray remote tasks, one CPU each; `address` None starts (or reuses) a local Ray instance."""

    address: str | None = None
    workers: int = 1
    threads: int = 1
    name: str = "ray"

    def __post_init__(self) -> None:
        try:
            import ray
        except ImportError:
            raise ImportError("--backend ray needs Ray: pip install 'chi0[ray]'") from None
        self._ray = ray
        if ray.is_initialized():
            return
        env = {"env_vars": {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": str(self.threads)}}
        if self.address is not None:
            check_address(self.address)
            start = time.monotonic()
            try:
                ray.init(address=self.address, runtime_env=env, log_to_driver=False)
            except Exception as exc:
                raise ConnectionError(f"--address {self.address}: could not join the Ray cluster after "
                                      f"{time.monotonic() - start:.0f} s: {exc}") from None
        else:
            ray.init(num_cpus=max(1, self.workers), include_dashboard=False, runtime_env=env, log_to_driver=False)

    def run(self, fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], *, retries: int = 0
            ) -> list[TaskOutcome]:
        ray = self._ray
        remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=retries > 0)(_ray_call)
        refs = [remote.remote(fn, self.threads, tuple(job)) for job in jobs]
        outcomes = []
        for ref in refs:
            try:
                outcomes.append(TaskOutcome(True, ray.get(ref), attempts=1))
            except ray.exceptions.RayTaskError as exc:  # the task raised: keep its own exception
                cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
                outcomes.append(TaskOutcome(False, error=_describe(cause), exception=cause, attempts=1 + retries))
            except ray.exceptions.RayError as exc:  # the worker died, or the node went away
                outcomes.append(TaskOutcome(False, error=f"worker process died: {type(exc).__name__}: "
                                            f"{str(exc).strip().splitlines()[0] if str(exc).strip() else ''}",
                                            exception=exc, attempts=1 + retries))
        return outcomes


def make_backend(name: str = "local", *, address: str | None = None, workers: int = 1,
                 threads: int = 1) -> Backend:
    """The backend called `name` ("local" or "ray")."""
    if name == "local":
        if address is not None:
            raise ValueError(f"--address {address}: only meaningful with --backend ray")
        return LocalBackend(workers=workers, threads=threads)
    if name == "ray":
        return RayBackend(address=address, workers=workers, threads=threads)
    raise ValueError(f"--backend {name!r}: expected one of {', '.join(BACKENDS)}")


def values(outcomes: Sequence[TaskOutcome]) -> list[Any]:
    """Every task's value; the first failed task's own exception is raised (after all finished)."""
    for o in outcomes:
        if not o.ok:
            if o.exception is not None and not isinstance(o.exception, BrokenProcessPool):
                raise o.exception
            raise RuntimeError(o.error or "task failed")
    return [o.value for o in outcomes]
