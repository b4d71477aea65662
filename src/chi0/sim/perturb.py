"""Deployment perturbations: slips out of a closed gripper, action noise, pushes of objects.

All draws come from the environment's seeded generator, so a perturbed rollout is
reproducible from its seed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from chi0.utils.config import from_dict

ACTING = ("slip_prob", "action_noise", "push_prob")
"""The fields that switch a perturbation on (the others shape one): what a task family may or may not apply."""


@dataclass(frozen=True)
class Perturbations:
    """What can go wrong during an episode (all off by default).

    slip_prob: probability, per control step while an object is held above the table, that it
        starts slipping: its friction drops to `slip_friction` for `slip_steps` control steps,
        so it slides out of the closed fingers under gravity.
    action_noise: standard deviation of Gaussian noise added to every commanded arm joint (rad)
        and to the normalised gripper command.
    push_prob: probability, per control step while an object rests on the table, of a push: a
        horizontal velocity kick of `push_speed` m/s in a random direction.
    """

    slip_prob: float = 0.0
    slip_steps: int = 15
    slip_friction: float = 0.02
    action_noise: float = 0.0
    push_prob: float = 0.0
    push_speed: float = 0.8

    def __post_init__(self) -> None:
        for name in ("slip_prob", "push_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"perturbations.{name}={v}: expected a probability in [0, 1]")
        for name in ("action_noise", "push_speed", "slip_friction"):
            if getattr(self, name) < 0:
                raise ValueError(f"perturbations.{name}={getattr(self, name)}: expected >= 0")
        if self.slip_steps < 1:
            raise ValueError(f"perturbations.slip_steps={self.slip_steps}: expected >= 1")

    @property
    def active(self) -> bool:
        return any(getattr(self, name) > 0 for name in ACTING)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def as_perturbations(value: Perturbations | dict[str, Any] | None) -> Perturbations:
    """Accept a `Perturbations`, a plain dict of its fields (e.g. from JSON) or None."""
    if value is None:
        return Perturbations()
    if isinstance(value, Perturbations):
        return value
    if isinstance(value, dict):
        return from_dict(Perturbations, value, where="perturbations")  # unknown keys are refused by name
    raise TypeError(f"perturbations: expected Perturbations, dict or None, got {type(value).__name__}")
