"""Simulated trials as shards on a task backend (local process pool or Ray), merged into one records file.

A trial's record depends on its seed alone (the env's initial state and perturbation stream and
the policy's noise are seeded per trial), so trials can be split into shards and run anywhere —
locally or on Ray — and the merged records are the same. A shard whose worker fails is retried
once; one that fails again is recorded as failed trials with the reason, so no trial leaves the
denominator. The recipe's evaluation (`chi0.recipe.trials`) and `chi0 eval sim --workers/--backend`
both run their trials through `run_sharded`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from pathlib import Path
from typing import Any

from chi0.eval.records import TrialRecord, append_records, read_records
from chi0.eval.sim import SimTrialConfig, run_sim_trials, trials_result
from chi0.utils import get_logger
from chi0.utils.backend import make_backend

__all__ = ["failed_trial_records", "run_sharded", "run_sim_trials_on", "trial_shards"]

log = get_logger(__name__)


def _trials_job(checkpoint: str, records: str, config: Any) -> str:
    """Run one shard of a model's simulated trials into `records` (a worker job; all or nothing)."""
    final = Path(records)
    if not final.is_file():
        tmp = final.with_suffix(".partial")
        tmp.unlink(missing_ok=True)
        run_sim_trials(checkpoint, tmp, config)
        tmp.replace(final)
    return str(final)


def trial_shards(checkpoint: str, records: Path, config: Any, shard: int) -> list[tuple[str, str, Any]]:
    """Split one model's trials into jobs of at most `shard` trials (trial seeds unchanged).

    A trial's record depends on its seed alone (the env and the policy noise are re-seeded per
    trial), so any split — and any backend — gives the same records.
    """
    if config.trials <= shard:
        return [(checkpoint, str(records), config)]
    return [(checkpoint, str(records.with_name(f"{records.stem}.shard{start:05d}.jsonl")),
             dataclasses.replace(config, seed=config.seed + start, trials=min(shard, config.trials - start)))
            for start in range(0, config.trials, shard)]


def failed_trial_records(config: Any, reason: str) -> list[Any]:
    """The trials of a shard whose worker failed twice: failed trials with the reason, never dropped."""
    return [TrialRecord(task=config.task, variant=config.label, success=False, duration_s=0.0, retries=0,
                        milestones=[], seed=config.seed + i, score=0.0,
                        extra={"buffer": config.buffer, "latency": config.latency, "failed_run": True,
                               "error": reason}) for i in range(config.trials)]


def run_sharded(jobs: list[tuple[str, Path, Any]], *, shard: int, workers: int = 1, threads: int = 1,
                backend: str = "local", address: str | None = None) -> list[str]:
    """Run every model's trials as shards of at most `shard` trials on `backend`; one records file per model.

    `jobs` are `(policy, records path, SimTrialConfig)`; a model whose records file exists is
    finished and reused. A shard is retried once; a shard that fails again is recorded as failed
    trials with the reason, so the denominator keeps every trial.
    """
    shards = [[] if Path(rec).is_file() else trial_shards(ckpt, Path(rec), conf, shard)
              for ckpt, rec, conf in jobs]
    todo = [s for model in shards for s in model if not Path(s[1]).is_file()]
    outcomes = {}
    if todo:
        runner = make_backend(backend, address=address, workers=workers, threads=threads)
        outcomes = dict(zip((s[1] for s in todo), runner.run(_trials_job, todo, retries=1)))
    for (_ckpt, rec, conf), model in zip(jobs, shards):
        target = Path(rec)
        if target.is_file():
            continue
        records = []
        for _ckpt, shard_path, shard_conf in model:
            res = outcomes.get(shard_path)
            if res is not None and not res.ok:
                log.warning("trials %s (seeds %d..%d) failed twice: %s", shard_conf.label, shard_conf.seed,
                            shard_conf.seed + shard_conf.trials - 1, res.error)
                records += failed_trial_records(shard_conf, res.error or "worker failed")
            else:
                records += read_records(shard_path)
        tmp = target.with_suffix(".merging")
        tmp.unlink(missing_ok=True)
        append_records(tmp, records)
        tmp.replace(target)
        if len(model) > 1:  # the model's own result (its whole config), as one unsharded run writes
            trials_result(target, conf, records, shards=len(model))
        for _c, shard_path, _conf in model:
            shard_file = Path(shard_path)
            if shard_file != target:  # merged: the shard files and their job results go
                shard_file.unlink(missing_ok=True)
                shard_file.with_name(shard_file.stem + ".result.json").unlink(missing_ok=True)
    return [str(rec) for _ckpt, rec, _conf in jobs]


def run_sim_trials_on(policy: str | os.PathLike[str], out: str | os.PathLike[str], config: SimTrialConfig, *,
                      workers: int = 1, threads: int = 1, backend: str = "local",
                      address: str | None = None) -> dict[str, Any]:
    """`run_sim_trials`, its trials split into `workers` shards run on `backend`; the same records.

    One local worker runs in this process, exactly as `run_sim_trials`. Otherwise the shards are
    written in a scratch folder beside `out`, merged in seed order, then appended to `out` (like
    `run_sim_trials`, an existing file is appended to), and the job result is written beside it.
    """
    if config.trials < 1:
        raise ValueError(f"trials: must be >= 1, got {config.trials}")
    if workers <= 1 and backend == "local":
        make_backend(backend, address=address)  # refuses a stray --address
        return run_sim_trials(policy, out, config)
    if config.video:
        raise ValueError("--video: render trials with --workers 1 --backend local (frames are written beside --out)")
    out = Path(out)
    scratch = out.with_name(f".{out.name}.shards")
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    try:
        merged = scratch / "merged.jsonl"
        shard = max(1, math.ceil(config.trials / max(1, workers)))
        run_sharded([(str(policy), merged, config)], shard=shard, workers=workers, threads=threads,
                    backend=backend, address=address)
        records = read_records(merged)
        append_records(out, records)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    failed = [r for r in records if (r.extra or {}).get("failed_run")]
    if failed:
        log.warning("eval sim: %d trial(s) recorded as failed runs: %s", len(failed), failed[0].extra["error"])
    return trials_result(out, config, records, fan_out={"workers": workers, "backend": backend, "address": address})
