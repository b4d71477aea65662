"""A model's simulated trials as shards on the recipe's backend, merged into one records file.

A trial's record depends on its seed alone (the env's initial state and perturbation stream and
the policy's noise are seeded per trial), so trials can be split into shards and run anywhere —
locally or on Ray — and the merged records are the same. A shard whose worker fails is retried
once; one that fails again is recorded as failed trials with the reason, so no trial leaves the
denominator.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from chi0.eval.records import TrialRecord, append_records, read_records
from chi0.eval.sim import run_sim_trials
from chi0.recipe.config import RecipeConfig
from chi0.recipe.parallel import fan_out, run_tasks
from chi0.utils import get_logger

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


def run_trial_jobs(jobs: list[tuple[str, Path, Any]], cfg: RecipeConfig) -> list[str]:
    """Run every model's trials as shards on the recipe's backend; one records file per model.

    A shard is retried once; a shard that fails again is recorded as failed trials with the
    reason, so the denominator keeps every trial.
    """
    shards = [[] if Path(rec).is_file() else trial_shards(ckpt, Path(rec), conf, cfg.trial_shard)
              for ckpt, rec, conf in jobs]  # a model whose records file exists is finished
    todo = [s for model in shards for s in model if not Path(s[1]).is_file()]
    outcomes = dict(zip((s[1] for s in todo), run_tasks(_trials_job, todo, retries=1, **fan_out(cfg))))
    for (_ckpt, rec, _conf), model in zip(jobs, shards):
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
        for _c, shard_path, _conf in model:
            shard = Path(shard_path)
            if shard != target:  # merged: the shard files and their job results go
                shard.unlink(missing_ok=True)
                shard.with_name(shard.stem + ".result.json").unlink(missing_ok=True)
    return [str(rec) for _ckpt, rec, _conf in jobs]
