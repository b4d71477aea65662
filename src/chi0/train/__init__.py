"""Training: one Accelerate-based loop (`fit`) for every model, and `train_policy` for chunk policies."""

from chi0.train.config import TrainConfig, apply_overrides
from chi0.train.fit import FitResult, evaluate, fit, lr_lambda, plot_losses

__all__ = ["FitResult", "TrainConfig", "apply_overrides", "evaluate", "fit", "lr_lambda", "plot_losses",
           "train_policy"]


def __getattr__(name: str):  # train_policy imports chi0.data lazily (it may be absent in a partial install)
    if name == "train_policy":
        from chi0.train.policy import train_policy

        return train_policy
    raise AttributeError(name)
