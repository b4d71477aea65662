"""Training: one Accelerate-based loop (`fit`) for every model, and `train_policy` for chunk policies."""

from chi0.train.config import TrainConfig, apply_overrides
from chi0.train.fit import FitResult, evaluate, fit, lr_lambda, plot_losses
from chi0.train.policy import train_policy

__all__ = ["FitResult", "TrainConfig", "apply_overrides", "evaluate", "fit", "lr_lambda", "plot_losses",
           "train_policy"]
