"""Stage Advantage (χ0's second pillar): stage annotation, advantage estimators, labelling, metrics.

- `stages`: boundaries files -> `stage_index`, `stage_progress_gt`, `progress_gt` columns;
- `model`/`training`: the `stage`, `direct` and `value` (RECAP-style) estimators;
- `labeling`: per-frame `advantage` and top-ε `advantage_indicator`, prompt variants;
- `metrics`/`evaluate`/`plots`: MSTD, SFR, fidelity, the variant comparison, Figure-4 plots.
"""

from chi0.advantage.evaluate import compare_estimators, comparison_markdown, evaluate_estimator
from chi0.advantage.labeling import (
    advantage_prompt,
    compute_advantages,
    label_dataset,
    label_table,
    progress_advantage,
    top_fraction_indicator,
)
from chi0.advantage.metrics import DEFAULT_SFR_DELTA, cumulative_value, mstd, sfr, signal_metrics
from chi0.advantage.model import (
    VARIANTS,
    AdvantageEstimator,
    EstimatorConfig,
    load_estimator,
    save_estimator,
)
from chi0.advantage.pairs import PairDataset, PairSampling
from chi0.advantage.stages import (
    StageBoundaries,
    annotate_dataset,
    episode_stage_columns,
    read_boundaries,
    validate_boundaries,
)
from chi0.advantage.synthetic import synthetic_episodes
from chi0.advantage.table import EpisodeTable, load_table
from chi0.advantage.training import AdvantageTrainConfig, train_estimator

__all__ = [
    "DEFAULT_SFR_DELTA",
    "VARIANTS",
    "AdvantageEstimator",
    "AdvantageTrainConfig",
    "EpisodeTable",
    "EstimatorConfig",
    "PairDataset",
    "PairSampling",
    "StageBoundaries",
    "advantage_prompt",
    "annotate_dataset",
    "compare_estimators",
    "comparison_markdown",
    "compute_advantages",
    "cumulative_value",
    "episode_stage_columns",
    "evaluate_estimator",
    "label_dataset",
    "label_table",
    "load_estimator",
    "load_table",
    "mstd",
    "progress_advantage",
    "read_boundaries",
    "save_estimator",
    "sfr",
    "signal_metrics",
    "synthetic_episodes",
    "top_fraction_indicator",
    "train_estimator",
    "validate_boundaries",
]
