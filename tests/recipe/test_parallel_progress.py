"""Parallel workers do not interleave their progress bars: the parent shows one bar over the jobs."""

from __future__ import annotations

from chi0.recipe.parallel import run_parallel

from .parallel_job import counted_job


def test_workers_bars_are_replaced_by_one_parent_bar(capfd, monkeypatch):
    monkeypatch.delenv("CHI0_NO_PROGRESS", raising=False)
    assert run_parallel(counted_job, [(3,), (4,)], workers=2) == [3, 6]
    err = capfd.readouterr().err
    assert "counted_job ×2" in err and "2/2" in err
    assert "inner-worker-bar" not in err
