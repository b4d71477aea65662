"""A model's simulated trials as shards on the recipe's backend, merged into one records file.

The sharding itself (any split, any backend, the same records; a shard that fails twice recorded
as failed trials) is `chi0.eval.shards`; this module runs it with the recipe's fan-out settings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from chi0.eval.shards import failed_trial_records, run_sharded, trial_shards
from chi0.recipe.config import RecipeConfig
from chi0.recipe.parallel import fan_out

__all__ = ["failed_trial_records", "run_trial_jobs", "trial_shards"]


def run_trial_jobs(jobs: list[tuple[str, Path, Any]], cfg: RecipeConfig) -> list[str]:
    """Run every model's trials as shards of `cfg.trial_shard` trials on the recipe's backend."""
    return run_sharded(jobs, shard=cfg.trial_shard, **fan_out(cfg))
