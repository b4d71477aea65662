"""Settings of the whole χ0 recipe; `RecipeConfig.quick()` keeps every step but shrinks the counts."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from typing import Any

from chi0.sim.operators import parse_mixture
from chi0.sim.perturb import as_perturbations
from chi0.sim.tasks import get_family
from chi0.utils.config import coerce

# The ablation grid: which pillars each variant uses.
VARIANTS: dict[str, tuple[str, ...]] = {
    "baseline": (),
    "MA": ("MA",),
    "SA": ("SA",),
    "TDA": ("TDA",),
    "MA+SA": ("MA", "SA"),
    "MA+TDA": ("MA", "TDA"),
    "SA+TDA": ("SA", "TDA"),
    "chi0": ("MA", "SA", "TDA"),
}

DAGGER_MODELS = ("grid/baseline", "dagger/heuristic")
"""The two models claim 5 compares: demonstrations only, and with heuristic DAgger."""

BACKENDS = ("local", "ray")

BUFFERS = ("sync", "naive_async", "temporal_ensembling", "aggregate", "rtc", "smoothing", "smoothing+rtc")


@dataclass(frozen=True)
class RecipeConfig:
    """Scale settings; the defaults finish within about 20 minutes on a 2-core CPU."""

    task: str = "transfer_cube"
    obs: str = "state"
    seed: int = 0
    # data
    operators: str | None = field(default="better:0.3,okay:0.4,worse:0.3",
                                  metadata={"help": "operator mixture of the demos; none: the flawless expert"})
    """Who demonstrates (`chi0.sim.operators` mixture): uneven human quality is where χ0 starts.
    None: the flawless scripted expert."""
    demo_episodes: int = 40
    heuristic_episodes: int = 12  # half are the OOD validation set, half join the TDA training data
    standard_episodes: int = 6
    mirror_ratio: float = 0.5
    time_scale_ratio: float = 0.3
    workers: int = 2
    # training: every policy fine-tunes one base pretrained on a related task (None: `<task>_mirrored`)
    pretrain_task: str | None = None
    pretrain_episodes: int = 40
    pretrain_steps: int = 1500  # 0: no pretraining (policies start from random init)
    share_pretrain: bool = False
    """Several training seeds fine-tune one base pretrained with the first seed (`<out>/pretrain_shared`),
    as χ0's fine-tunes all start from one π0.5: the claims are about fine-tunes, and the pretraining is then
    paid once. False: every training seed pretrains its own base."""
    train_steps: int = 1000
    """Steps of every fine-tune. transfer_cube's learning curve (docs/train.md) gives 48 % at ~800 steps and 64 % at
    ~1,450 (delay 0, no slips); 500 steps left the recipe's baseline at 20 % under its delay and slips."""
    batch_size: int = 256  # the default policy's tuned batch (chi0.train.presets.PRESET_OPTIM)
    fine_tune_lr: float | None = None
    """Peak learning rate of every fine-tune of the pretrained base. None: the trainer's own (4e-3, the rate
    tuned for training from scratch). The pretraining always uses the trainer's rate."""
    n_subsets: int = 3
    """Candidates per merge: three, not four, so that each fine-tune can have the steps it needs in 20 minutes."""
    merge_strategies: tuple[str, ...] = ("average", "gradient_descent", "greedy")
    """The paper's strategies (uniform, gradient-descent α, greedy); `chi0.arithmetic` also has
    `inverse_loss` and `greedy_soup` (the quick profile runs every one)."""
    merge_val_batches: int = 4
    gd_iterations: int = 20
    estimator_steps: int = 450
    estimator_seeds: tuple[int, ...] = (0, 1)
    advantage_interval: int = 50
    advantage_top: float = 0.3
    # evaluation
    trials: int = 50
    latency: int = 8
    request_every: int = 10  # a chunk request every 10 ticks: 5 Hz inference at 50 Hz control
    buffer_delays: tuple[int, ...] = (8,)  # the recipe's injected delay (claim 6)
    buffer_trials: int = 50
    dagger_trials: int = 0
    """Paired trials for claim 5's two models (demos only, + heuristic DAgger) when above `trials`: the
    `dagger_trials` step runs the difference on the seeds after the grid's, and claim 5 pools both. 0 (or
    at most `trials`): the grid's trials alone."""
    slip_prob: float = 0.001
    """Per held control step. 0.01 halved transfer_cube's full-data policy (54 % -> 24 %, sync, delay 8, 50
    trials) and held handover_bin's at 0 %: slips then decide every comparison, not the pillars."""
    action_noise: float = 0.0
    max_steps: int | None = None  # None: the task's episode limit
    threads: int = 1  # torch threads: small models train fastest on one thread per process
    seeds: tuple[int, ...] | None = None
    """Training seeds: the whole recipe runs once per seed (`<out>/seed_<s>`) and the claims pool
    them with a hierarchical bootstrap. None: the one seed `seed`, in `<out>` itself."""
    trial_shard: int = 25
    """Trials per job when a model's trials fan out (records do not depend on the split)."""
    backend: str = "local"
    """Where trainings and trial shards run: "local" (process pool) or "ray"."""
    address: str | None = None
    """Ray cluster address HOST:PORT (backend "ray"); None starts a local Ray instance."""
    budget_s: float | None = 1200.0
    """Wall time the profile is sized for on 2 cores; the run says before its first step when its ETA is over."""
    max_train_time_s: float | None = None
    """A time budget for every training (`TrainConfig.max_time_s`): its schedule ends and it stops by then,
    and its train_result.json records the step it stopped at. None: trainings run their steps."""
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def quick(cls, **overrides: Any) -> RecipeConfig:
        """Every step of the recipe at toy counts (about 3 minutes on 2 cores): checks the wiring."""
        base = dict(budget_s=180.0, demo_episodes=8, pretrain_episodes=4, pretrain_steps=40, heuristic_episodes=4, standard_episodes=2, train_steps=40, batch_size=32,
                    merge_val_batches=2, gd_iterations=3, estimator_steps=40, estimator_seeds=(0,), trials=2,
                    buffer_delays=(8,), buffer_trials=1, dagger_trials=3, max_steps=150, workers=2,
                    merge_strategies=("average", "inverse_loss", "gradient_descent", "greedy", "greedy_soup"))
        base.update(overrides)
        return cls(**base)

    @classmethod
    def paper(cls, **overrides: Any) -> RecipeConfig:
        """Every step at decisive size on the long-horizon, mixed-operator setting (`--profile paper`).

        handover_bin (three cubes, six stages, ≥ 20 s expert episodes) demonstrated by a mix of
        better / okay / worse operators, under slips and the 8-step inference delay, each trial under the
        task's own limit (1.5x the mean kept mixed-operator demonstration, docs/sim.md "Trial limits").

        Sized from the learning curve (docs/train.md): a handover_bin policy leaves the floor only after
        ~6,000 steps at batch 256 (26 % at 10 minutes, 38 % at 20 on one core, delay 0), where the run of
        2026-12-21 gave each fine-tune 1,000 steps at batch 64 and every variant sat at 0 %. The budget
        goes where the curve says it matters: 5,000-step fine-tunes of a base pretrained 6,000 steps, three
        candidates per merge instead of four (20 fine-tunes instead of 24), and one training seed of 150
        paired trials per cell (claims on success then use the exact McNemar test). One seed, not two of 100
        trials sharing one pretraining (`--seeds 0,1 --trials 100`, ~4 h; `share_pretrain` is on): the run
        fits one sitting of about 3 hours on 2 cores.

        Slips at 0.001 per held control step (about one every 20 s of carrying), not 0.01: handover_bin
        carries three cubes for most of a trial, and the 2026-12-22 run's full-data policy (sync, delay 8,
        50 trials) succeeded 56 % of the time without slips, 42 % at 0.001, 26 % at 0.002, 14 % at 0.004
        and 0 % at 0.01, where nearly every trial ended on a dropped cube it never picked up again. At 0.01
        the whole grid sat at 0-8 % and no claim could move (docs/results.md, "before").

        300 trials per buffer, where the grid has 150 per cell: claim 6 compares buffers whose success
        rates are small (5-18 % at 100 trials on 2026-12-22, differences of 6-7 points against a
        detectable 10-13), and a buffer trial is cheap (one policy, no training), so its cells get the
        trials that make such a difference decidable (detectable ~7 points at 300).

        450 paired trials for claim 5's two models (demos only, + heuristic DAgger; `dagger_trials`): at
        the grid's 150 their −8 points had an interval of [−17.5, +2.4] against a detectable ~14, and the
        300 further trials of two models cost ~15 minutes, not a second evaluation of the grid.
        """
        base = dict(budget_s=4 * 3600.0, task="handover_bin", seeds=None, share_pretrain=True, demo_episodes=80,
                    pretrain_episodes=60, pretrain_steps=6000, train_steps=5000, batch_size=256, n_subsets=3,
                    heuristic_episodes=16, standard_episodes=8, estimator_steps=600, trials=150, buffer_trials=300,
                    dagger_trials=450, buffer_delays=(8,), latency=8, trial_shard=50,
                    merge_strategies=("average", "gradient_descent", "greedy"))
        base.update(overrides)
        return cls(**base)

    @classmethod
    def towel(cls, **overrides: Any) -> RecipeConfig:
        """The paper profile's recipe on the garment task (`--profile towel`): towel_fold, one training seed.

        Not yet run to the end (2026-12-22). The cloth costs several times a rigid task per control step,
        so it has one training seed (claims on success then use the exact McNemar test over its 100
        paired trials) and 4,000-step fine-tunes; the ETA rescales its cost model after the first step
        and says before the first one if the 4 h do not fit.
        """
        base = dict(budget_s=4 * 3600.0, task="towel_fold", seeds=None, demo_episodes=60, pretrain_episodes=40,
                    pretrain_steps=4000, train_steps=4000, batch_size=256, n_subsets=3, heuristic_episodes=12,
                    standard_episodes=6, estimator_steps=600, trials=100, buffer_trials=50, buffer_delays=(8,),
                    latency=8, slip_prob=0.0, trial_shard=25, merge_strategies=("average", "gradient_descent", "greedy"))
        base.update(overrides)
        return cls(**base)

    def __post_init__(self) -> None:  # a RecipeConfig that exists is a valid one (chi0.utils.config)
        if self.demo_episodes < self.n_subsets + 1:
            raise ValueError(f"demo_episodes={self.demo_episodes}: need at least n_subsets+1={self.n_subsets + 1}")
        if self.heuristic_episodes < 2:
            raise ValueError(f"heuristic_episodes={self.heuristic_episodes}: need >= 2 (validation + training)")
        if not 0.0 < self.advantage_top < 1.0:
            raise ValueError(f"advantage_top={self.advantage_top}: expected in (0, 1)")
        if self.trials < 1:
            raise ValueError(f"trials={self.trials}: need >= 1 trial per model")
        if self.buffer_trials < 1:
            raise ValueError(f"buffer_trials={self.buffer_trials}: need >= 1 trial per buffer cell")
        if self.dagger_trials < 0:
            raise ValueError(f"dagger_trials={self.dagger_trials}: need >= 0 (0: the grid's trials alone)")
        if self.train_steps < 1:
            raise ValueError(f"train_steps={self.train_steps}: need >= 1")
        if self.seeds is not None:
            coerce(self, "seeds", tuple(int(s) for s in self.seeds))
            if not self.seeds:
                raise ValueError("seeds: need at least one training seed")
            dup = sorted({s for s in self.seeds if self.seeds.count(s) > 1})
            if dup:
                raise ValueError(f"seeds={','.join(map(str, self.seeds))}: duplicate seed(s) {dup}; "
                                 "each training seed runs once")
        if self.operators is not None:
            try:
                parse_mixture(self.operators)
            except KeyError as exc:  # an unknown profile name is a bad value like any other here
                raise ValueError(exc.args[0]) from None
        if self.trial_shard < 1:
            raise ValueError(f"trial_shard={self.trial_shard}: need >= 1")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r}: expected one of {', '.join(BACKENDS)}")
        for name in ("mirror_ratio", "time_scale_ratio"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}={value}: expected in [0, 1]")
        try:
            family = get_family(self.task)
        except KeyError as exc:  # an unknown task is a bad value like any other here
            raise ValueError(exc.args[0]) from None
        family.check_perturbations(as_perturbations(self.perturbations))

    @property
    def perturbations(self) -> dict[str, float]:
        """What the recipe's evaluation trials perturb (the `Perturbations` fields it sets)."""
        return {"slip_prob": self.slip_prob, "action_noise": self.action_noise}

    @property
    def training_seeds(self) -> tuple[int, ...]:
        return self.seeds if self.seeds is not None else (self.seed,)

    @property
    def shares_pretrain(self) -> bool:
        """Whether the pretraining runs once for every training seed (it has several to share it)."""
        return self.share_pretrain and len(self.training_seeds) > 1 and self.pretrain_steps > 0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def replace(self, **changes: Any) -> RecipeConfig:
        return dataclasses.replace(self, **changes)


PROFILES = {
    "default": lambda **overrides: RecipeConfig(**overrides),
    "quick": RecipeConfig.quick,
    "paper": RecipeConfig.paper,
    "towel": RecipeConfig.towel,
}
"""Named recipe sizes (`chi0 demo --profile NAME`)."""


def profile_config(name: str, **overrides: Any) -> RecipeConfig:
    """The `RecipeConfig` of profile `name` with `overrides`; unknown names fail naming the known ones."""
    if name not in PROFILES:
        raise ValueError(f"--profile {name!r}: unknown profile; expected one of {', '.join(PROFILES)}")
    return PROFILES[name](**overrides)
