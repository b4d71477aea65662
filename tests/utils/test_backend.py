"""Backends: the local pool and Ray give the same results; crashes are retried once, then reported."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

from chi0.utils.backend import LocalBackend, check_address, make_backend, values


def square(x: int) -> int:
    return x * x


def fail_with_value_error(x: int) -> int:
    raise ValueError(f"bad job {x}")


def crash_once(marker: str, x: int) -> int:
    """Kills its worker process the first time (no marker file yet), succeeds the second time."""
    path = Path(marker)
    if not path.exists():
        path.write_text("crashed")
        os._exit(3)
    return x + 100


def crash_always(x: int) -> int:
    if x == 1:
        os._exit(4)
    return x


def test_local_pool_returns_results_in_job_order() -> None:
    out = LocalBackend(workers=2).run(square, [(i,) for i in range(5)])
    assert values(out) == [0, 1, 4, 9, 16]


def test_task_exceptions_are_raised_as_themselves() -> None:
    out = LocalBackend(workers=2).run(fail_with_value_error, [(1,), (2,)])
    assert [o.ok for o in out] == [False, False]
    with pytest.raises(ValueError, match="bad job 1"):
        values(out)


def test_a_crashed_worker_is_retried_once(tmp_path: Path) -> None:
    (tmp_path / "done").write_text("")  # this job does not crash
    out = LocalBackend(workers=2).run(crash_once, [(str(tmp_path / "m"), 1), (str(tmp_path / "done"), 2)],
                                      retries=1)
    assert values(out) == [101, 102]
    assert out[0].attempts == 2


def test_a_worker_that_crashes_twice_is_reported_and_spares_the_others() -> None:
    out = LocalBackend(workers=2).run(crash_always, [(0,), (1,), (2,)], retries=1)
    assert [o.ok for o in out] == [True, False, True]
    assert [o.value for o in out if o.ok] == [0, 2]
    assert "worker process died" in out[1].error
    assert out[1].attempts == 2


def test_address_of_nothing_fails_fast_naming_it() -> None:
    with socket.socket() as s:  # a free port with nothing listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(ConnectionError, match=f"127.0.0.1:{port}"):
        check_address(f"127.0.0.1:{port}")
    assert time.monotonic() - start < 30
    with pytest.raises(ValueError, match="HOST:PORT"):
        check_address("nonsense")


def test_unknown_backend_and_stray_address_are_one_line_errors() -> None:
    with pytest.raises(ValueError, match="--backend 'slurm'"):
        make_backend("slurm")
    with pytest.raises(ValueError, match="only meaningful with --backend ray"):
        make_backend("local", address="1.2.3.4:6379")


@pytest.fixture(scope="module")
def ray_backend():
    ray = pytest.importorskip("ray")
    # Ray workers import this test module by name: give them the path pytest put on sys.path
    tests_root = str(Path(__file__).resolve().parents[1])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": tests_root + os.pathsep + str(Path(tests_root).parent)}})
    try:
        yield make_backend("ray", workers=2)
    finally:
        ray.shutdown()


def test_ray_gives_the_local_results(ray_backend) -> None:
    jobs = [(i,) for i in range(6)]
    assert values(ray_backend.run(square, jobs)) == values(LocalBackend(workers=2).run(square, jobs))


def test_ray_reports_task_errors_and_crashes(ray_backend, tmp_path: Path) -> None:
    out = ray_backend.run(fail_with_value_error, [(7,)])
    assert not out[0].ok and "bad job 7" in out[0].error
    out = ray_backend.run(crash_once, [(str(tmp_path / "m"), 5)], retries=1)
    assert values(out) == [105]
    out = ray_backend.run(crash_always, [(1,), (2,)], retries=1)
    assert [o.ok for o in out] == [False, True]
    assert "died" in out[0].error
