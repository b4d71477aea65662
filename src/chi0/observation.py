"""One observation, two key conventions, one set of checks.

An observation reaches a policy from several sides: a chi0 robot or dataset (LeRobot keys:
`observation.state`, `observation.environment_state`, `observation.images.<cam>` uint8 HWC,
`task`), an openpi client (`state`, `images: {cam: CHW|HWC}`, `prompt`, or the flat LIBERO/DROID
style `observation/<name>`), the policy server, the checkpoint adapter and DAgger's recorder.
This module is the one place that maps openpi ↔ LeRobot in both directions (`lerobot_sources` /
`from_openpi`, `to_openpi`) and the one set of structural checks — each error one line naming
the key, what came and what was expected (`ObservationError`, `MissingKey`) — that the server,
the client, `policy/adapter.py` and `dagger/collect.py` run, as openpi shares its transforms
between training and inference.

The checks look at structure only (keys, dtypes, shapes, strings), never at array contents, so
the server can check a request layout once and replay the result on every request laid out the
same way (`chi0.deploy.serve.server.ObservationPlan`); NaN/inf checks are per request there.
It sits beside `keys.py` below every layer (numpy and `chi0.keys` only), so any layer may use it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from chi0.keys import ENV_KEY, IMAGE_PREFIX, STATE_KEY, TASK_KEY, camera_key, with_indicator

__all__ = ["OPENPI_KEYS", "MissingKey", "ObservationError", "as_array", "check_image", "check_observation",
           "check_task", "check_vector", "conversions", "from_openpi", "lerobot_sources", "to_float32", "to_openpi",
           "value_at"]

OPENPI_KEYS = {"state": STATE_KEY, "prompt": TASK_KEY}
"""openpi's flat names for LeRobot keys (its images live in an `images` map: `lerobot_sources`)."""


class ObservationError(ValueError):
    """An observation a policy cannot be asked with (missing key, wrong shape or dtype); the message
    is one line naming the key, what came and what was expected."""


class MissingKey(ObservationError, KeyError):
    """A key the policy needs is not in the observation (a `KeyError` too, for callers that catch one)."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


# -- openpi ↔ LeRobot -----------------------------------------------------------------------------
def lerobot_sources(msg: Mapping[Any, Any]) -> dict[str, tuple[Any, ...]]:
    """For every LeRobot key of an observation sent in either convention, its path in `msg`
    (`(key,)` or `("images", cam)`). LeRobot keys pass through; openpi's `state`/`prompt`, its
    `images` map and its flat `observation/<a>/<b>` names become LeRobot's."""
    if not isinstance(msg, Mapping):
        raise ObservationError(f"request: expected a map (observation dict), got {type(msg).__name__}")
    source: dict[str, tuple[Any, ...]] = {}
    for key, value in msg.items():
        if not isinstance(key, str):
            raise ObservationError(f"request: keys must be strings, got {key!r}")
        if key == "images":
            if not isinstance(value, Mapping):
                raise ObservationError(f"images: expected a map camera -> array, got {type(value).__name__}")
            for cam in value:
                source[camera_key(cam)] = (key, cam)
            continue
        dest = key
        if key.startswith("observation/"):  # openpi's flat LIBERO/DROID style
            dest = "observation." + key.split("/", 1)[1].replace("/", ".")
        elif not key.startswith("observation"):
            dest = OPENPI_KEYS.get(key, key)
        source[dest] = (key,)
    return source


def value_at(msg: Mapping[Any, Any], path: tuple[Any, ...]) -> Any:
    """The value at a `lerobot_sources` path of `msg`."""
    return msg[path[0]] if len(path) == 1 else msg[path[0]][path[1]]


def from_openpi(msg: Mapping[Any, Any]) -> dict[str, Any]:
    """An observation in either convention as LeRobot keys (values as sent, not yet checked)."""
    return {key: value_at(msg, path) for key, path in lerobot_sources(msg).items()}


def to_openpi(obs: Mapping[str, Any], *, indicator: str | None = None) -> dict[str, Any]:
    """A LeRobot-key observation as openpi's ALOHA-style servers expect it: `state`,
    `images: {cam: CHW uint8}` and `prompt` (with the χ0 reference's ", Advantage: <indicator>"
    suffix when an indicator is given; openpi servers know no other way to receive it)."""
    msg: dict[str, Any] = {"images": {}}
    for key, value in obs.items():
        if key == STATE_KEY:
            msg["state"] = np.asarray(value)
        elif key.startswith(IMAGE_PREFIX):
            img = np.asarray(value)
            msg["images"][key.rsplit(".", 1)[1]] = np.ascontiguousarray(img.transpose(2, 0, 1))
        elif key == TASK_KEY:
            msg["prompt"] = value
    if indicator is not None:
        msg["prompt"] = with_indicator(msg.get("prompt", ""), indicator)
    return msg


# -- checks ---------------------------------------------------------------------------------------
def as_array(value: Any, key: str, *, kinds: str, ndim: int) -> np.ndarray:
    """`value` as an ndarray of one of the dtype `kinds` with `ndim` dimensions (a rectangular list
    is converted), or `ObservationError` naming the key."""
    if type(value) is np.ndarray and value.dtype.kind in kinds and value.ndim == ndim:  # the usual case
        return value
    if isinstance(value, list):
        try:
            value = np.asarray(value)
        except ValueError as exc:
            raise ObservationError(f"{key}: not a rectangular array ({exc})") from None
    if not isinstance(value, np.ndarray):
        raise ObservationError(f"{key}: expected a numpy array, got {type(value).__name__}")
    if value.dtype.kind not in kinds:
        raise ObservationError(f"{key}: dtype {value.dtype} not allowed (expected kinds {kinds!r})")
    if value.ndim != ndim:
        raise ObservationError(f"{key}: expected {ndim} dimensions, got shape {list(value.shape)}")
    return value


def check_vector(value: Any, key: str, dim: int | None) -> np.ndarray:
    """A numeric vector (`observation.state`, `observation.environment_state`) of `dim` values."""
    vec = as_array(value, key, kinds="biuf", ndim=1)
    if dim and vec.shape[0] != dim:
        raise ObservationError(f"{key}: expected shape [{dim}], got {list(vec.shape)}")
    return vec


def check_image(value: Any, key: str, hw: tuple[int, int] | None = None) -> bool:
    """A uint8 camera frame `[H, W, 3]` or `[3, H, W]` (of height and width `hw` when given);
    returns whether it is channel-first (to be transposed to LeRobot's HWC)."""
    img = as_array(value, key, kinds="u", ndim=3)
    if img.dtype.itemsize != 1:  # kind "u" and one byte: uint8
        raise ObservationError(f"{key}: expected uint8, got {img.dtype}")
    shape, chw = img.shape, False
    if shape[-1] != 3 and shape[0] == 3:
        shape, chw = (*shape[1:], shape[0]), True
    if shape[-1] != 3:
        raise ObservationError(f"{key}: expected [H, W, 3] or [3, H, W], got {list(shape)}")
    if hw is not None and tuple(shape[:2]) != tuple(hw):
        raise ObservationError(f"{key}: expected uint8 HWC shape {[*hw, 3]}, got {list(img.shape)}")
    return chw


def check_task(value: Any) -> str:
    if not isinstance(value, str):
        raise ObservationError(f"task: expected a string, got {type(value).__name__}")
    return value


def to_float32(value: Any) -> np.ndarray:
    """A writeable float32 copy; float64 beyond float32's range becomes ±inf silently here (the
    server refuses it per request, naming the key)."""
    value = np.asarray(value) if isinstance(value, list) else value
    if value.dtype == np.float32:
        return value.copy()
    with np.errstate(over="ignore", invalid="ignore"):
        return value.astype(np.float32)


def _hwc(value: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(value.transpose(1, 2, 0))


def conversions(obs: Mapping[str, Any], *, state_dim: int | None = None, env_state_dim: int | None = None,
                cameras: Iterable[str] = ()) -> dict[str, Callable[[Any], Any]]:
    """Check a LeRobot-key observation's structure; return, per key that needs one, the conversion
    to the canonical form (float32 vectors, HWC uint8 images).

    Needs `observation.state` (of `state_dim` values) when `state_dim` is given,
    `observation.environment_state` when `env_state_dim` is, and every camera of `cameras` (names
    or full keys). Any image present must be a uint8 frame and
    `task`, when present, a string. Raises `MissingKey` / `ObservationError` naming the key.
    """
    out: dict[str, Callable[[Any], Any]] = {}
    for key, dim in ((STATE_KEY, state_dim), (ENV_KEY, env_state_dim)):
        if key in obs:
            check_vector(obs[key], key, dim)
            out[key] = to_float32
        elif dim:
            raise MissingKey(f"{key}: missing (expected float32 [{dim}])")
    for key in [k for k in obs if k.startswith(IMAGE_PREFIX)]:
        if check_image(obs[key], key):
            out[key] = _hwc
    for cam in cameras:
        if camera_key(cam) not in obs:
            raise MissingKey(f"{camera_key(cam)}: missing (the policy uses camera {cam!r})")
    if TASK_KEY in obs:
        check_task(obs[TASK_KEY])
    return out


def check_observation(obs: Mapping[str, Any], **expected: Any) -> dict[str, Any]:
    """`obs` checked (see `conversions`, whose keyword arguments it takes) and in canonical form:
    float32 vectors (copies), HWC uint8 images, everything else as given."""
    convert = conversions(obs, **expected)
    return {k: convert[k](v) if k in convert else v for k, v in obs.items()}
