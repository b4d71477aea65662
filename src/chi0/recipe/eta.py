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
TRAIN_STEP_FIXED_S = 0.012  # one optimiser step of the default policy, the part that does not grow with the batch
TRAIN_SAMPLE_S = 0.00021  # ... and its cost per sample of the batch (data, loss, backward, AdamW; the training loop
# measured at 15 steps/s at batch 256 with the other core busy, 2026-12-22; compute alone: 22 ms at 64, 49 ms at 256)
EPISODE_STEP_S = 0.0025  # one control step of an expert collection episode (expert + writer)
ESTIMATOR_STEP_S = 0.02  # one optimiser step of an advantage estimator (a small MLP: 10-12 s per 600 steps measured)
TRIAL_STEP_S = 0.00115  # one control step of a batched simulated trial (sim + its share of the policy; handover_bin, bench_eval in-process)


def train_step_s(batch_size: int) -> float:
    """CPU-seconds of one optimiser step of the default policy at `batch_size`."""
    return TRAIN_STEP_FIXED_S + TRAIN_SAMPLE_S * batch_size


def _episode_steps(cfg: RecipeConfig) -> int:
    return int(cfg.max_steps or get_task(cfg.task).max_steps)


def step_parts(cfg: RecipeConfig) -> dict[str, list[tuple[float, int]]]:
    """Every recipe step for one training seed as `(CPU-seconds, independent jobs)` parts: a part of
    n jobs runs on min(n, workers) processes, one part after another (a training is one job, a
    collection's episodes or an evaluation's trial shards are many)."""
    ep = _episode_steps(cfg)
    train = cfg.train_steps * train_step_s(cfg.batch_size)
    collect = ep * EPISODE_STEP_S
    trial = ep * TRIAL_STEP_S
    n_strategies = len(cfg.merge_strategies)
    models = len(VARIANTS) + 2 * n_strategies + 4  # grid, both validations, single best, SA and DAgger checks
    shards = max(1, -(-cfg.trials // max(1, cfg.trial_shard)))
    more = max(0, cfg.dagger_trials - cfg.trials)
    return {
        "pretrain": [(cfg.pretrain_episodes * collect, cfg.pretrain_episodes),
                     (cfg.pretrain_steps * train_step_s(cfg.batch_size), 1)],
        "demos": [(cfg.demo_episodes * collect * (1.5 if cfg.operators else 1.0), cfg.demo_episodes)],
        "heuristic_dagger": [(cfg.heuristic_episodes * collect * 1.5, 1)],
        "model_arithmetic": [((cfg.n_subsets + 1) * train, cfg.n_subsets + 1),
                             (2 * n_strategies * cfg.merge_val_batches * 0.5, 1)],
        "stage_advantage": [(3 * len(cfg.estimator_seeds) * cfg.estimator_steps * ESTIMATOR_STEP_S, 1), (3 * train, 3)],
        "tda_data": [(cfg.standard_episodes * trial * 1.5, 1), (2 * train, 2)],
        "combinations": [((1 + 3 * cfg.n_subsets) * train, 1 + 3 * cfg.n_subsets)],  # one batch: SA+TDA + 3 merges' candidates
        "buffers": [(len(BUFFERS) * len(cfg.buffer_delays) * cfg.buffer_trials * trial,
                     len(BUFFERS) * -(-cfg.buffer_trials // max(1, cfg.trial_shard)))],  # shards of trial_shard trials
        "evaluate": [(models * cfg.trials * trial, models * shards)],
        "dagger_trials": [(2 * more * trial, 2 * -(-more // max(1, cfg.trial_shard)))],  # claim 5's two models
    }


def step_costs(cfg: RecipeConfig) -> dict[str, float]:
    """Estimated CPU-seconds of every recipe step for one training seed."""
    return {step: sum(cpu for cpu, _ in parts) for step, parts in step_parts(cfg).items()}


def step_walls(cfg: RecipeConfig) -> dict[str, float]:
    """Estimated wall seconds of every recipe step for one training seed on `cfg.workers` processes:
    n jobs of equal size take ceil(n / workers) rounds."""
    workers = max(1, cfg.workers)
    return {step: sum(cpu / jobs * -(-jobs // workers) for cpu, jobs in parts if jobs > 0)
            for step, parts in step_parts(cfg).items()}


@dataclass
class RecipeClock:
    """Progress of a whole run (every seed, every step) in estimated work, and the ETA it implies.

    Progress counts CPU work; the ETA counts wall time, each step's estimate rescaled by how much
    longer (or shorter) the finished steps took here than their estimates."""

    cfg: RecipeConfig
    done: float = 0.0
    done_wall: float = 0.0
    measured_s: float = 0.0
    estimated_s: float = 0.0
    _costs: dict[str, float] = field(default_factory=dict)
    _walls: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._costs = step_costs(self.cfg)
        self._walls = step_walls(self.cfg)
        seeds = len(self.cfg.training_seeds)
        self.total = sum(self._costs.values()) * seeds
        self.total_wall = sum(self._walls.values()) * seeds
        if self.cfg.shares_pretrain:  # paid once, not once per seed
            self.total -= self._costs["pretrain"] * (seeds - 1)
            self.total_wall -= self._walls["pretrain"] * (seeds - 1)

    def finished(self, step: str, seconds: float | None) -> None:
        """Count `step` as done; `seconds` is its measured wall time (None: reused from an earlier run)."""
        self.done += self._costs.get(step, 0.0)
        self.done_wall += self._walls.get(step, 0.0)
        if seconds is not None:
            self.measured_s += seconds
            self.estimated_s += self._walls.get(step, 0.0)

    def eta_s(self) -> float:
        """Seconds left: the estimate for what remains, rescaled by how fast the steps run here."""
        scale = self.measured_s / self.estimated_s if self.estimated_s > 0 else 1.0
        return max(0.0, self.total_wall - self.done_wall) * scale

    def line(self) -> str:
        pct = 100.0 * self.done / self.total if self.total else 100.0
        return f"{pct:.0f} % of the run done, ETA {format_duration(self.eta_s())}"


def format_duration(seconds: float) -> str:
    whole = max(0, round(seconds))
    h, rem = divmod(whole, 3600)
    m, s = divmod(rem, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {s:02d} s"
