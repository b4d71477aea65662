"""The recipe's named sizes and its ETA: what each profile promises, and an ETA that learns the machine."""

from __future__ import annotations

import pytest

from chi0.recipe.config import PROFILES, RecipeConfig, profile_config
from chi0.recipe.eta import RecipeClock, format_duration, step_costs, step_walls, train_step_s
from chi0.recipe.pipeline import STEP_FUNCTIONS
from chi0.sim import TASKS
from chi0.sim.tasks import get_task


def test_default_profile_is_decisive_and_starts_from_uneven_operators() -> None:
    cfg = profile_config("default")
    assert cfg.trials >= 50 and cfg.buffer_trials >= 50
    assert cfg.operators and set(dict(p.split(":") for p in cfg.operators.split(","))) == {"better", "okay", "worse"}
    assert cfg.latency in cfg.buffer_delays  # claim 6 compares the buffers at the recipe's delay


def test_paper_profile_is_the_long_horizon_mixed_operator_setting() -> None:
    cfg = profile_config("paper")
    assert cfg.task in TASKS and get_task(cfg.task).max_steps >= 1000  # ≥ 20 s at 50 Hz
    assert cfg.operators
    seeds = len(cfg.training_seeds)  # a cell pools its paired trials over the training seeds
    assert cfg.trials * seeds >= 150 and cfg.buffer_trials * seeds >= 100
    # with more seeds they fine-tune one base (the claims are about fine-tunes)
    assert profile_config("paper", seeds=(0, 1)).shares_pretrain
    assert cfg.latency == 8 and cfg.latency in cfg.buffer_delays and cfg.slip_prob > 0
    # each fine-tune gets the steps the handover_bin curve needs to leave the floor (docs/train.md)
    assert cfg.train_steps * cfg.batch_size >= 1_000_000


def test_towel_profile_is_the_recipe_on_the_garment() -> None:
    cfg = profile_config("towel")
    assert cfg.task == "towel_fold" and cfg.operators and cfg.budget_s == 4 * 3600
    assert cfg.latency in cfg.buffer_delays and cfg.trials >= 50


def test_a_towel_recipe_with_rigid_perturbations_is_refused_before_it_runs() -> None:
    assert profile_config("towel").slip_prob == 0.0  # slips act on rigid objects only (docs/sim.md)
    with pytest.raises(ValueError, match="towel_fold.*slip_prob"):
        profile_config("towel", slip_prob=0.01)
    with pytest.raises(ValueError, match="unknown sim task 'no_such_task'"):
        RecipeConfig(task="no_such_task")


def test_profile_overrides_apply_and_are_validated() -> None:
    assert profile_config("paper", trials=7).trials == 7
    with pytest.raises(ValueError, match="trials=0"):
        profile_config("paper", trials=0)
    with pytest.raises(ValueError, match="sloppy"):
        RecipeConfig(operators="better:0.5,sloppy:0.5")


def test_every_step_has_a_cost_and_bigger_profiles_cost_more() -> None:
    costs = {name: step_costs(make()) for name, make in PROFILES.items()}
    for name, per_step in costs.items():
        assert set(per_step) == set(STEP_FUNCTIONS)
        cfg = PROFILES[name]()
        off = {"dagger_trials"} if cfg.dagger_trials <= cfg.trials else set()  # claim 5's further trials: none asked
        assert all(v > 0 for k, v in per_step.items() if k not in off) and all(per_step[k] == 0 for k in off), name
    total = {name: sum(c.values()) * len(PROFILES[name]().training_seeds) for name, c in costs.items()}
    assert total["quick"] < total["default"] < total["paper"]


def test_eta_rescales_by_the_measured_speed_and_ignores_reused_steps() -> None:
    cfg = RecipeConfig.quick()
    clock = RecipeClock(cfg)
    prior = clock.eta_s()
    assert prior > 0
    first = next(iter(STEP_FUNCTIONS))
    clock.finished(first, None)  # reused from an earlier run: no speed information
    assert clock.eta_s() < prior
    left = clock.eta_s()
    cost = step_walls(cfg)["demos"]
    clock.finished("demos", 4 * cost)  # this machine runs 4x slower than the model says
    expected = (left - cost) * 4
    assert clock.eta_s() == pytest.approx(expected)
    assert "ETA" in clock.line() and "% of the run done" in clock.line()


def test_wall_estimates_count_rounds_of_jobs_not_a_flat_share_of_the_workers() -> None:
    one = RecipeConfig.quick(workers=1)
    assert step_walls(one) == pytest.approx(step_costs(one))  # one process: wall = CPU
    two = RecipeConfig.quick(workers=2, n_subsets=4)
    train = two.train_steps * train_step_s(two.batch_size)  # one fine-tuning
    merges = step_costs(two)["model_arithmetic"] - 5 * train
    # 5 trainings on 2 processes: 3 rounds, not 2.5; the pretrain's one training gets no second process
    assert step_walls(two)["model_arithmetic"] == pytest.approx(3 * train + merges)
    assert step_walls(two)["pretrain"] > step_costs(two)["pretrain"] / 2
    # the combinations step trains SA+TDA and three merges' candidates in one batch: 13 jobs, 7 rounds
    assert step_walls(two)["combinations"] == pytest.approx(7 * train)


def test_format_duration() -> None:
    assert format_duration(59.6) == "1 min 00 s"
    assert format_duration(3 * 3600 + 125) == "3 h 02 min"


def test_shared_pretraining_is_paid_once_in_the_eta() -> None:
    own = RecipeConfig.quick(seeds=(0, 1, 2))
    shared = own.replace(share_pretrain=True)
    assert shared.shares_pretrain and not own.shares_pretrain
    assert not RecipeConfig.quick(share_pretrain=True).shares_pretrain  # one seed: nothing to share
    saved = RecipeClock(own).total_wall - RecipeClock(shared).total_wall
    assert saved == pytest.approx(2 * step_walls(own)["pretrain"])


def test_a_training_step_costs_more_at_a_bigger_batch_but_less_per_sample() -> None:
    assert train_step_s(256) > train_step_s(64)
    assert train_step_s(256) / 256 < train_step_s(64) / 64


def test_fine_tunes_take_their_own_learning_rate_and_the_pretraining_keeps_the_trainers() -> None:
    from chi0.recipe.pipeline import build_steps, train_overrides
    from chi0.train import TrainConfig

    cfg = RecipeConfig(fine_tune_lr=1e-3)
    assert train_overrides(cfg, "base/ckpt")["lr"] == 1e-3
    assert "lr" not in train_overrides(cfg, None, steps=cfg.pretrain_steps)  # the pretraining: TrainConfig's rate
    assert "lr" not in train_overrides(RecipeConfig(), "base/ckpt")
    assert TrainConfig(**train_overrides(cfg, "base/ckpt")).lr == 1e-3
    # a new rate re-runs the fine-tunes (and everything after them), never the pretraining or the data
    old, new = ({s.name: s.fingerprint() for s in build_steps(c)} for c in (RecipeConfig(), cfg))
    assert [name for name in old if old[name] != new[name]] == ["model_arithmetic"]
