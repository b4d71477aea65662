"""Model Arithmetic: merge candidates trained on disjoint subsets, θ = Σ αᵢ θᵢ, with α chosen on validation data.

- `merge_checkpoints` — the streaming merge (chi0, LeRobot and plain safetensors checkpoints).
- `run_merge` / `MergeConfig` — choose α with named strategies, write merge(s) and `merge_report.json`.
- `MergeProblem`, `choose_alpha`, `STRATEGIES` — the strategies on in-memory candidates.
- `LossEvaluator`, `TorchLossEvaluator` — validation loss with fixed batches, noise and time.
- `HookLossEvaluator`, `LossContext` — the same for any format through a user loss function
  (`chi0 merge --loss module:function`; `chi0.arithmetic.lerobot_act:act_loss` for LeRobot ACT).
- `mix_stat_group` — normalisation statistics of the α-mixture (mean/std moments, quantiles via the CDF).
- `run_model_arithmetic` / `WorkflowConfig` — the whole pillar: split, train, merge, compare.
"""

from chi0.arithmetic.api import ALL_STRATEGIES, MergeConfig, run_merge
from chi0.arithmetic.checkpoint import Checkpoint, open_checkpoint
from chi0.arithmetic.evaluator import STATS_PREFIX, LossEvaluator, TorchLossEvaluator, fixed_batches
from chi0.arithmetic.loss_hook import HookLossEvaluator, LossContext, hook_evaluator, load_loss_function
from chi0.arithmetic.merge import METHODS, MergeResult, merge_checkpoints, merge_naive, normalize_weights
from chi0.arithmetic.stats_mix import mix_stat_group
from chi0.arithmetic.strategies import STRATEGIES, MergeProblem, StrategyResult, choose_alpha, mix_states
from chi0.arithmetic.validation import build_problem, chi0_evaluator, load_candidate_state
from chi0.arithmetic.workflow import WorkflowConfig, run_model_arithmetic

__all__ = [
    "ALL_STRATEGIES",
    "METHODS",
    "STATS_PREFIX",
    "STRATEGIES",
    "Checkpoint",
    "HookLossEvaluator",
    "LossContext",
    "LossEvaluator",
    "MergeConfig",
    "MergeProblem",
    "MergeResult",
    "StrategyResult",
    "TorchLossEvaluator",
    "WorkflowConfig",
    "build_problem",
    "chi0_evaluator",
    "choose_alpha",
    "fixed_batches",
    "hook_evaluator",
    "load_candidate_state",
    "load_loss_function",
    "merge_checkpoints",
    "merge_naive",
    "mix_stat_group",
    "mix_states",
    "normalize_weights",
    "open_checkpoint",
    "run_merge",
    "run_model_arithmetic",
]
