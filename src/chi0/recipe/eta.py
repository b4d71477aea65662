"""How long the rest of a recipe run will take: a cost model of its steps, calibrated as it runs.

The steps differ by orders of magnitude (a dataset merge against 10,000 simulated trials), so an
ETA from "steps done / steps left" is useless. Each step's cost is estimated in CPU-seconds from
the counts in `RecipeConfig` (training steps, episodes, trials, episode length); the first
estimate uses per-unit costs measured on a 2-core development machine, and once a step has run,
the ratio of measured to estimated time rescales what is left, so a faster or slower machine
corrects the ETA after the first step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from chi0.recipe.config import BUFFERS, VARIANTS, RecipeConfig
from chi0.sim.tasks import get_task

# CPU-seconds per unit, measured on the development machine (one core, 1 torch thread)
TRAIN_STEP_S = 0.1  # one optimiser step at batch 64 of the default PolicyConfig (data loading included; 0.08-0.13 measured)
EPISODE_STEP_S = 0.0025  # one control step of an expert collection episode (expert + writer)
TRIAL_STEP_S = 0.00115  # one control step of a batched simulated trial (sim + its share of the policy; handover_bin, bench_eval in-process)


def _episode_steps(cfg: RecipeConfig) -> int:
    return int(cfg.max_steps or get_task(cfg.task).max_steps)


def step_costs(cfg: RecipeConfig) -> dict[str, float]:
    """Estimated CPU-seconds of every recipe step for one training seed."""
    ep = _episode_steps(cfg)
    train = cfg.train_steps * TRAIN_STEP_S * cfg.batch_size / 64
    collect = ep * EPISODE_STEP_S
    trial = ep * TRIAL_STEP_S
    n_strategies = len(cfg.merge_strategies)
    models = len(VARIANTS) + 2 * n_strategies + 4  # grid, both validations, single best, SA and DAgger checks
    return {
        "pretrain": cfg.pretrain_episodes * collect + cfg.pretrain_steps * TRAIN_STEP_S * cfg.batch_size / 64,
        "demos": cfg.demo_episodes * collect * (1.5 if cfg.operators else 1.0),
        "heuristic_dagger": cfg.heuristic_episodes * collect * 1.5,
        "model_arithmetic": (cfg.n_subsets + 1) * train + 2 * n_strategies * cfg.merge_val_batches * 0.5,
        "stage_advantage": 3 * len(cfg.estimator_seeds) * cfg.estimator_steps * TRAIN_STEP_S + 3 * train,
        "tda_data": cfg.standard_episodes * trial * 1.5 + 2 * train,
        "combinations": (1 + 3 * cfg.n_subsets) * train,
        "buffers": len(BUFFERS) * len(cfg.buffer_delays) * cfg.buffer_trials * trial,
        "evaluate": models * cfg.trials * trial,
    }


@dataclass
class RecipeClock:
    """Progress of a whole run (every seed, every step) in estimated work, and the ETA it implies."""

    cfg: RecipeConfig
    done: float = 0.0
    measured_s: float = 0.0
    estimated_s: float = 0.0
    _costs: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._costs = step_costs(self.cfg)
        self.total = sum(self._costs.values()) * len(self.cfg.training_seeds)
        self._parallel = max(1, self.cfg.workers)

    def finished(self, step: str, seconds: float | None) -> None:
        """Count `step` as done; `seconds` is its measured wall time (None: reused from an earlier run)."""
        cost = self._costs.get(step, 0.0)
        self.done += cost
        if seconds is not None:
            self.measured_s += seconds
            self.estimated_s += cost / self._parallel

    def eta_s(self) -> float:
        """Seconds left: the estimate for what remains, rescaled by how fast the steps run here."""
        scale = self.measured_s / self.estimated_s if self.estimated_s > 0 else 1.0
        return (self.total - self.done) / self._parallel * scale

    def line(self) -> str:
        pct = 100.0 * self.done / self.total if self.total else 100.0
        return f"{pct:.0f} % of the run done, ETA {format_duration(self.eta_s())}"


def format_duration(seconds: float) -> str:
    whole = max(0, round(seconds))
    h, rem = divmod(whole, 3600)
    m, s = divmod(rem, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {s:02d} s"
