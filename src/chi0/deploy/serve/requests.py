"""One server request → (LeRobot observation, `predict_chunk` kwargs), and the reply's actions checked.

The key mapping (openpi or LeRobot names) and the structural checks are `chi0.observation`'s,
the ones the client, the checkpoint adapter and DAgger use; what is the server's own is the plan
that replays them on every request of one layout (`ObservationPlan`), the chi0 protocol
extensions (`prefix`, `delay`, `indicator`: the policy layer's checks) and the per-request
value checks (NaN/inf after the cast to the policy's dtype, on inputs and on the chunk sent back).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from chi0.keys import TASK_KEY
from chi0.observation import ObservationError, as_array, conversions, lerobot_sources, to_float32, value_at
from chi0.policy.protocol import check_delay, check_indicator, check_prefix

__all__ = ["POLICY_DTYPE", "ObservationPlan", "PolicyOutputError", "RequestError", "check_actions",
           "check_finite_inputs", "normalize_observation", "plan_observation"]

RequestError = ObservationError
"""An observation the policy cannot be asked with (missing key, wrong shape or dtype): answered
with a `bad request` text frame, the connection stays open."""

POLICY_DTYPE = np.dtype(np.float32)
"""What numeric inputs become before the policy sees them; finiteness is checked after this cast,
because a float64 1e300 is finite but turns into inf as float32."""


class PolicyOutputError(RuntimeError):
    """The policy produced something that must not be sent (non-finite or mis-shaped actions)."""


def all_finite(values: np.ndarray) -> bool:
    """Whether a float array holds no NaN/inf, in one numpy call: its float64 sum is finite exactly
    then (NaN and ±inf propagate, inf − inf is NaN; finite float32/float64 values of any realistic
    count cannot overflow a float64 sum... except float64 near 1.8e308, which the cast to float32
    has already turned into inf)."""
    return math.isfinite(values.sum(dtype=np.float64))


def check_finite_inputs(obs: Mapping[str, Any], kwargs: Mapping[str, Any]) -> None:
    """Raise `RequestError` naming the key if any float input is NaN/inf as `POLICY_DTYPE`.

    Runs after `normalize_observation` (which has cast state/environment state/prefix); integer
    inputs (images) are finite by construction.
    """
    for key, value in (*obs.items(), *kwargs.items()):
        if type(value) is np.ndarray and value.dtype.kind == "f":
            cast = value if value.dtype == POLICY_DTYPE else to_float32(value)
            if not all_finite(cast):
                bad = int(np.size(cast) - np.count_nonzero(np.isfinite(cast)))
                raise RequestError(f"{key}: {bad} value(s) NaN or inf as {POLICY_DTYPE} (the policy's dtype)")


def check_actions(chunk: Any) -> np.ndarray:
    """The policy's chunk as float32 `[H, A]`, or `PolicyOutputError`: nothing non-finite is ever sent."""
    actions = np.asarray(chunk, dtype=np.float32)
    if actions.ndim != 2:
        raise PolicyOutputError(f"policy returned actions of shape {list(actions.shape)}, expected [H, A]")
    if not all_finite(actions):
        bad = int(actions.size - np.count_nonzero(np.isfinite(actions)))
        raise PolicyOutputError(f"policy returned {bad} of {actions.size} action values NaN or inf; not sent")
    return actions


def _checked_prefix(value: Any, action_dim: int | None) -> np.ndarray:
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # overflow to inf: refused with the key named
            return check_prefix(as_array(value, "prefix", kinds="biuf", ndim=2), action_dim)
    except RequestError:
        raise
    except ValueError as exc:
        raise RequestError(str(exc)) from None


class ObservationPlan:
    """How `normalize_observation` turned one request into (observation, kwargs): for every output
    key, where in the request it came from and what was done to it.

    Every check that plan made depends only on the request's structure — keys, dtypes, shapes,
    strings and numbers — never on array contents, so it holds for any request of the same
    `codec.FrameLayout` (whose bytes outside the array payloads are identical): `apply` replays
    the plan on such a request without redoing the checks. Value checks (NaN/inf) stay per request.
    """

    __slots__ = ("steps",)

    def __init__(self, steps: list[tuple[bool, str, tuple[Any, ...] | None, Any]]) -> None:
        self.steps = steps
        """(into kwargs?, key, source path in the request or None for a constant, transform or constant)"""

    def apply(self, msg: Mapping[Any, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        obs: dict[str, Any] = {}
        kwargs: dict[str, Any] = {}
        for to_kwargs, key, path, fn in self.steps:
            if path is None:
                value = fn
            else:  # `chi0.observation.value_at`, inline: this runs on every request
                value = msg[path[0]] if len(path) == 1 else msg[path[0]][path[1]]
                if fn is not None:
                    value = fn(value)
            (kwargs if to_kwargs else obs)[key] = value
        return obs, kwargs


def normalize_observation(msg: Any, metadata: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """Turn a decoded request into (LeRobot observation, predict_chunk kwargs), validating it.

    Accepts LeRobot or openpi key names; checks `observation.state` against `state_dim`, each
    metadata camera as uint8 `[H, W, 3]` (CHW is transposed), and the RTC/indicator extensions.
    """
    return plan_observation(msg, metadata).apply(msg)


def plan_observation(msg: Any, metadata: Any) -> ObservationPlan:
    """Validate a decoded request's structure and return the plan that normalises it (see
    `ObservationPlan`); `RequestError` names the first problem."""
    source = lerobot_sources(msg)
    obs = {key: value_at(msg, path) for key, path in source.items()}
    transform: dict[str, Any] = conversions(obs, state_dim=getattr(metadata, "state_dim", None),
                                            cameras=getattr(metadata, "cameras", ()) or ())
    obs[TASK_KEY] = obs.get(TASK_KEY, "")
    kwargs: dict[str, Any] = {}
    try:  # the policy layer's own checks: what the server accepts, the policy accepts
        prefix = obs.pop("prefix", None)
        if prefix is not None:
            transform["prefix"] = functools.partial(_checked_prefix, action_dim=getattr(metadata, "action_dim", None))
            transform["prefix"](prefix)  # its shape is checked now (its values again per request)
            kwargs["prefix"] = prefix
        if "delay" in obs:
            kwargs["delay"] = check_delay(obs.pop("delay"))
        if "indicator" in obs:
            kwargs["indicator"] = check_indicator(obs.pop("indicator"))
    except RequestError:
        raise
    except ValueError as exc:
        raise RequestError(str(exc)) from None
    steps: list[tuple[bool, str, tuple[Any, ...] | None, Any]] = []
    for to_kwargs, values in ((False, obs), (True, kwargs)):
        for key, value in values.items():
            if key in transform:  # a source value and what is done to it
                steps.append((to_kwargs, key, source[key], transform.get(key)))
            elif isinstance(value, str | int | type(None)) and not isinstance(value, bool | np.ndarray):
                steps.append((to_kwargs, key, None, value))  # task, delay, indicator: immutable constants
            else:
                steps.append((to_kwargs, key, source[key], None))  # passed through as sent
    return ObservationPlan(steps)
