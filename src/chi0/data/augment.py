"""Spatio-temporal augmentation: mirrored episodes and speed variation, at zero robot time.

Two augmentations widen P_train (DESIGN.md, Train-Deploy Alignment):

* **mirror** — the episode as it would look in a left/right mirrored world: every image is
  flipped horizontally, the left and right camera streams are swapped (a centred camera is
  only flipped), the left and right arm blocks of state and action are swapped
  (`[0:7] ↔ [7:14]` in the 14-d dual-arm layout) and the per-joint sign map of the mirrored
  kinematics is applied. The reference release swaps blocks without any sign change; for a
  real arm that is not a mirror (a waist turning left must turn right in the mirror), so chi0
  ships sign maps per robot.
* **time-scale** — for a fraction of episodes keep every N-th frame and rewrite timestamps at
  the original fps, so the same motion plays N times faster.

The pure functions here work on episode arrays (numpy dicts); `mirror_dataset` and
`time_scale_dataset` apply them to a whole LeRobot dataset through the data layer's reader and
writer. This module imports nothing from `chi0.sim` (the data layer knows no simulator): the
ALOHA preset is a constant here, and a test checks it equals the map the simulator derives from
its MuJoCo model.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chi0.data.create import append_dataset, create_dataset
from chi0.data.dataset import open_dataset
from chi0.data.format import output_version
from chi0.keys import ACTION_KEY, ENV_KEY, STATE_KEY, camera_name
from chi0.utils import get_logger, progress, summary_line, write_result
from chi0.utils.atomic import make_temp_dir, swap_into

log = get_logger(__name__)

# ---------------------------------------------------------------------------------------------
# Sign maps
# ---------------------------------------------------------------------------------------------
# A mirror is a reflection of the world through the robot's plane of symmetry. Expressed in one
# arm's own base frame it is a reflection of that arm's lateral axis (y -> -y), so a joint whose
# axis is perpendicular to the arm's sagittal plane (pitch: shoulder, elbow, wrist angle) keeps
# its angle, and a joint whose axis lies in that plane (yaw: waist; roll: forearm roll, wrist
# rotate) changes sign. Grippers keep their opening. This assumes joint zeros are symmetric
# (true of these URDF/MJCF models); maps are per arm: [6 joints, gripper].

ALOHA_SIGN_MAP: tuple[float, ...] = (-1.0, 1.0, 1.0, -1.0, 1.0, -1.0, 1.0)
"""ALOHA / ViperX 300s (gym-aloha MJCF `vx300s_left.xml`): waist z, shoulder y, elbow y,
forearm_roll x, wrist_angle y, wrist_rotate x, gripper. Checked against the simulator's
derived map by `tests/data/test_sign_maps.py`."""

PIPER_SIGN_MAP: tuple[float, ...] = (-1.0, 1.0, 1.0, -1.0, 1.0, -1.0, 1.0)
"""AgileX Piper: joint1 base yaw, joint2 shoulder pitch, joint3 elbow pitch, joint4 forearm roll,
joint5 wrist pitch, joint6 wrist roll, gripper. ASSUMPTION from the arm's published kinematic
structure (yaw-pitch-pitch-roll-pitch-roll); not verified on hardware — check with one mirrored
replay before training on it, or pass a custom JSON map."""

ARX_SIGN_MAP: tuple[float, ...] = (-1.0, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0)
"""ARX X5/R5: from the ARX5 URDF (joint1 axis z = yaw, joint2/3/4 axis y = pitch, joint5 axis z
= wrist yaw, joint6 axis x = wrist roll), gripper. ASSUMPTION that the deployed arms use that
URDF's joint conventions and symmetric zeros; not verified on hardware."""

ROBOT_SIGN_MAPS: dict[str, tuple[float, ...]] = {
    "aloha": ALOHA_SIGN_MAP,
    "piper": PIPER_SIGN_MAP,
    "arx": ARX_SIGN_MAP,
    "swap-only": (1.0,) * 7,  # the reference release's mirror: swap blocks, no sign change
}

# Features other than state/action that carry the dual-arm joint layout and mirror the same way.
DEFAULT_ARM_FEATURES: tuple[str, ...] = (STATE_KEY, ACTION_KEY, "observation.velocity",
                                         "observation.effort")

_LEFT_RIGHT = re.compile(r"(left|right)", re.IGNORECASE)


def _as_sign_vector(values: Sequence[float], arm_dim: int, where: str) -> np.ndarray:
    signs = np.asarray(values, dtype=np.float64).reshape(-1)
    if signs.size == arm_dim:
        signs = np.concatenate([signs, signs])
    elif signs.size != 2 * arm_dim:
        raise ValueError(f"{where}: sign map has {signs.size} entries, expected {arm_dim} (one arm: joints + "
                         f"gripper) or {2 * arm_dim} (both arms) for a {2 * arm_dim}-d dual-arm layout")
    if not np.all(np.isin(signs, (-1.0, 1.0))):
        raise ValueError(f"{where}: sign map entries must be +1 or -1, got {signs.tolist()}")
    if not np.array_equal(signs[:arm_dim], signs[arm_dim:]):
        raise ValueError(f"{where}: left and right halves of the sign map differ ({signs[:arm_dim].tolist()} vs "
                         f"{signs[arm_dim:].tolist()}); a mirror must be its own inverse, so both arms need "
                         f"the same map")
    return signs


def load_sign_map(robot: str | os.PathLike[str] | Sequence[float], arm_dim: int = 7) -> np.ndarray:
    """The `[2·arm_dim]` sign vector for a preset name, a JSON file, or explicit values.

    A JSON file holds `{"signs": [...]}` (arm_dim or 2·arm_dim entries of ±1) or a bare list;
    it may also hold `"cameras": {"a": "b"}`, read by `load_camera_map`.
    """
    if isinstance(robot, str | os.PathLike) and str(robot) in ROBOT_SIGN_MAPS:
        return _as_sign_vector(ROBOT_SIGN_MAPS[str(robot)], arm_dim, f"robot preset {robot!r}")
    if isinstance(robot, str | os.PathLike):
        path = Path(robot)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such sign-map file, and not a robot preset "
                                    f"(expected one of {sorted(ROBOT_SIGN_MAPS)} or a JSON file)")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        values = data.get("signs") if isinstance(data, dict) else data
        if not isinstance(values, list):
            raise ValueError(f"{path}: expected a JSON list of ±1 or an object with key 'signs'")
        return _as_sign_vector(values, arm_dim, str(path))
    return _as_sign_vector(robot, arm_dim, "sign map")


def load_camera_map(path: str | os.PathLike[str]) -> dict[str, str] | None:
    """The optional `"cameras"` mapping of a custom JSON map file (None if absent or a preset)."""
    if str(path) in ROBOT_SIGN_MAPS or not Path(path).is_file():
        return None
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    cams = data.get("cameras") if isinstance(data, dict) else None
    if cams is None:
        return None
    if not isinstance(cams, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in cams.items()):
        raise ValueError(f"{path}: 'cameras' must map camera names to camera names, got {cams!r}")
    return dict(cams)


# ---------------------------------------------------------------------------------------------
# Pure array transforms
# ---------------------------------------------------------------------------------------------


def mirror_arms(values: np.ndarray, signs: np.ndarray) -> np.ndarray:
    """Swap the left/right halves of the last axis and apply the sign map: `signs ⊙ swap(x)`."""
    values = np.asarray(values)
    dim = values.shape[-1]
    if dim != signs.size or dim % 2:
        raise ValueError(f"arm vector has {dim} values, sign map has {signs.size}; expected equal, even sizes")
    half = dim // 2
    swapped = np.concatenate([values[..., half:], values[..., :half]], axis=-1)
    return (swapped * signs.astype(values.dtype, copy=False)).astype(values.dtype, copy=False)


def mirror_poses(values: np.ndarray) -> np.ndarray:
    """Mirror `[..., 7k]` object poses (x, y, z, qw, qx, qy, qz per object) through the plane x = 0:
    x -> -x, and the quaternion of M·R·M (M = diag(-1, 1, 1)) is (qw, qx, -qy, -qz)."""
    values = np.array(values, copy=True)
    if values.shape[-1] % 7:
        raise ValueError(f"environment_state has {values.shape[-1]} values; 'poses' mirroring expects 7 per "
                         f"object (x, y, z, qw, qx, qy, qz)")
    signs = np.tile(np.array([-1, 1, 1, 1, 1, -1, -1], dtype=values.dtype), values.shape[-1] // 7)
    return values * signs


ENV_STATE_MODES = ("keep", "poses", "drop", "custom")


def flip_images(images: np.ndarray) -> np.ndarray:
    """Flip HWC (or THWC) uint8 images left-right (the width axis is -2)."""
    images = np.asarray(images)
    if images.ndim not in (3, 4):
        raise ValueError(f"images must be HWC or THWC, got shape {images.shape}")
    return np.ascontiguousarray(images[..., ::-1, :])


def resolve_camera_map(camera_keys: Sequence[str], mapping: Mapping[str, str] | None = None) -> dict[str, str]:
    """Full camera -> camera map (an involution) for the dataset's cameras.

    With no `mapping`, cameras pair by name: one containing "left" pairs with the same name
    with "right" (`cam_left_wrist` ↔ `cam_right_wrist`, `hand_left` ↔ `hand_right`); a camera with
    neither word is centred and maps to itself. An explicit `mapping` may use full feature keys
    or short names; it is made symmetric, and cameras it does not name keep the default rule.
    """
    keys = list(camera_keys)
    by_short = {camera_name(k): k for k in keys}

    def full(name: str, where: str) -> str:
        if name in keys:
            return name
        if name in by_short:
            return by_short[name]
        raise KeyError(f"{where}: camera {name!r} is not in the dataset (it has {sorted(by_short)})")

    out: dict[str, str] = {}
    for src, dst in (mapping or {}).items():
        a, b = full(src, "camera map"), full(dst, "camera map")
        for x, y in ((a, b), (b, a)):
            if out.get(x, y) != y:
                raise ValueError(f"camera map: {camera_name(x)!r} is mapped to both {camera_name(out[x])!r} and "
                                 f"{camera_name(y)!r}; a mirror pairs each camera with exactly one")
            out[x] = y
    for key in keys:
        if key in out:
            continue
        short = camera_name(key)
        if not _LEFT_RIGHT.search(short):
            out[key] = key
            continue
        partner_short = _LEFT_RIGHT.sub(lambda m: _swap_word(m.group(0)), short)
        if partner_short not in by_short:
            raise ValueError(f"camera {short!r} looks one-sided but the dataset has no {partner_short!r} "
                             f"(cameras: {sorted(by_short)}); give an explicit camera map")
        out[key] = by_short[partner_short]
    return out


def mirror_task(task: str) -> str:
    """The task string of the mirrored episode: the words left and right swapped (case kept)."""
    return _LEFT_RIGHT.sub(lambda m: _swap_word(m.group(0)), task)


def _swap_word(word: str) -> str:
    swapped = "right" if word.lower() == "left" else "left"
    if word.isupper():
        return swapped.upper()
    if word[0].isupper():
        return swapped.capitalize()
    return swapped


@dataclass(frozen=True)
class MirrorConfig:
    """How to mirror: `robot` is a preset name or a JSON map file; `signs` overrides it."""

    robot: str = "aloha"
    signs: Sequence[float] | None = None
    camera_map: Mapping[str, str] | None = None
    arm_features: tuple[str, ...] = DEFAULT_ARM_FEATURES
    swap_task_words: bool = True
    """Swap the words left/right in task strings ("…with the right arm" mirrors to "…with the left arm")."""
    environment_state: str = "keep"
    """`observation.environment_state`: "keep" (copied; warned), "poses" (rigid object poses mirrored
    through x = 0, the simulator's world layout), "drop" (left out of the output) or "custom"
    (`environment_state_mirror` maps the rows: a layout only its task knows)."""
    environment_state_mirror: Callable[[np.ndarray], np.ndarray] | None = None
    """For "custom": `[T, D]` rows -> their mirror, same shape. The data layer knows no task's layout;
    `chi0.sim.mirror.environment_state_mirror(task)` is the simulator's (the towel's cloth descriptor)."""
    ratio: float = 1.0
    merge: bool = False
    seed: int = 0
    episode_info: Callable[[dict[str, Any], np.ndarray], dict[str, Any]] | None = None
    """Mirror of a source episode's metadata (given it and the sign map), merged into the mirrored
    episode's: e.g. `chi0.sim.mirror.mirror_sim_info` writes the mirrored simulator initial state and
    task, so the mirrored episodes replay in the simulator (`chi0 data mirror` uses it on sim data)."""

    def __post_init__(self) -> None:  # a MirrorConfig that exists is a valid one (chi0.utils.config)
        if self.environment_state not in ENV_STATE_MODES:
            raise ValueError(f"environment_state: expected one of {ENV_STATE_MODES}, got {self.environment_state!r}")
        if (self.environment_state == "custom") != (self.environment_state_mirror is not None):
            raise ValueError("environment_state='custom' needs environment_state_mirror, and only 'custom' "
                             f"uses one (got environment_state={self.environment_state!r})")


def mirror_frame(frame: Mapping[str, Any], signs: np.ndarray, camera_map: Mapping[str, str],
                 arm_features: Sequence[str] = DEFAULT_ARM_FEATURES) -> dict[str, Any]:
    """One mirrored frame (or episode dict of `[T, ...]` arrays): images flipped and moved to their
    partner camera, dual-arm features swapped and signed; everything else unchanged."""
    out = dict(frame)
    for src, dst in camera_map.items():
        if src in frame:
            out[dst] = flip_images(frame[src])
    for name in arm_features:
        if name in frame:
            out[name] = mirror_arms(np.asarray(frame[name]), signs)
    return out


def time_scale_indices(length: int, factor: int) -> np.ndarray:
    """Frames kept by speeding an episode up `factor` times: 0, N, 2N, ... (< length)."""
    check_factor(factor)
    if length < 1:
        raise ValueError(f"episode length must be >= 1, got {length}")
    return np.arange(0, length, factor, dtype=np.int64)


def check_factor(factor: int) -> None:
    if int(factor) != factor or factor < 2:
        raise ValueError(f"time-scale factor must be an integer >= 2 (keep every N-th frame), got {factor!r}")


def time_scale_episode(episode: Mapping[str, Any], factor: int, fps: float) -> dict[str, Any]:
    """Keep every `factor`-th frame of an episode dict of `[T, ...]` arrays and rewrite the clock:
    `frame_index` 0..T'-1 and `timestamp = frame_index / fps` (the original rate, so the motion
    plays `factor` times faster). Stage and progress columns are sub-sampled with their frames:
    they label states, and the kept states are unchanged."""
    lengths = {len(v) for v in episode.values() if isinstance(v, np.ndarray) and v.ndim >= 1}
    if len(lengths) != 1:
        raise ValueError(f"episode arrays have different lengths {sorted(lengths)}; expected one length T")
    (length,) = lengths
    keep = time_scale_indices(length, factor)
    out: dict[str, Any] = {}
    for key, value in episode.items():
        out[key] = value[keep] if isinstance(value, np.ndarray) and value.ndim >= 1 else value
    n = len(keep)
    out["frame_index"] = np.arange(n, dtype=np.int64)
    out["timestamp"] = (np.arange(n, dtype=np.float64) / float(fps)).astype(np.float32)
    return out


def choose_episodes(num_episodes: int, ratio: float, seed: int = 0) -> list[int]:
    """`round(ratio · n)` episodes (at least 1 when ratio > 0), drawn without replacement, sorted."""
    if not 0.0 <= ratio <= 1.0 or math.isnan(ratio):
        raise ValueError(f"ratio must be in [0, 1] (the fraction of episodes to augment), got {ratio}")
    count = round(ratio * num_episodes)
    if ratio > 0 and num_episodes > 0:
        count = max(count, 1)
    rng = np.random.default_rng(seed)
    return sorted(int(e) for e in rng.choice(num_episodes, size=count, replace=False))


# ---------------------------------------------------------------------------------------------
# Dataset level
# ---------------------------------------------------------------------------------------------

_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index", "task")


@dataclass
class AugmentResult:
    out: Path
    source_episodes: list[int]
    num_episodes: int
    num_frames: int
    extra: dict[str, Any] = field(default_factory=dict)


def _writer_kwargs(ds: Any) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    for spec in ds.features.values():
        info = spec.get("info") or {}
        if spec.get("dtype") == "video" and info.get("video.codec"):
            kwargs["video_codec"] = info["video.codec"]
            break
    robot_type = getattr(ds, "robot_type", None)
    if robot_type:
        kwargs["robot_type"] = robot_type
    return kwargs


def _user_features(ds: Any) -> dict[str, dict[str, Any]]:
    return {k: dict(v) for k, v in ds.features.items() if k not in _BOOKKEEPING}


def _episode_start(ds: Any, episode: int) -> int:
    return int(sum(ds.episode_lengths[:episode]))


def _episode_arrays(ds: Any, episode: int, keep: np.ndarray) -> dict[str, Any]:
    """The kept frames of one source episode as `[T', ...]` arrays (videos decoded in one pass)."""
    start = _episode_start(ds, episode)
    cols = ds.episode(episode)
    features = _user_features(ds)
    out: dict[str, Any] = {k: np.asarray(cols[k])[keep] for k in features if k in cols}
    for key in ds.camera_keys:
        if key in getattr(ds, "video_keys", ()):
            out[key] = ds.video_frames(key, episode, keep)
        else:
            out[key] = np.stack([ds.image(key, start + int(i)) for i in keep])
    tasks = [ds.tasks[int(t)] for t in np.asarray(cols["task_index"])[keep]]
    out["task"] = np.asarray(tasks, dtype=object)
    return out


def _copy_frames(ds: Any, writer: Any, episode: int, transform, keep: np.ndarray | None = None) -> int:
    """Feed one source episode through `transform(episode arrays)` into `writer`; returns frames written."""
    length = int(ds.episode_lengths[episode])
    indices = np.asarray(keep if keep is not None else np.arange(length), dtype=np.int64)
    arrays = transform(_episode_arrays(ds, episode, indices))
    for t in range(len(indices)):
        frame = {k: v[t] for k, v in arrays.items()}
        frame["task"] = str(frame["task"])
        writer.add_frame(frame)
    return len(indices)


def _write_augmented(src: Any, aug_root: Path, episodes: list[int], transform, keep_fn, info_fn,
                     desc: str, merge: bool, drop: tuple[str, ...] = (), format: str | None = None) -> int:
    """Write the augmented episodes to `aug_root` (after a copy of every original when `merge`), in the
    source's version unless `format` says otherwise."""
    version = output_version(format, src.version)
    if merge and src.version == version:
        # Copy the original as it is (files stay bit-identical), then append the augmented episodes.
        shutil.copytree(src.root, aug_root)
        writer = append_dataset(aug_root)
    else:
        features = {k: v for k, v in _user_features(src).items() if k not in drop}
        writer = create_dataset(aug_root, fps=src.fps, features=features, codebase_version=version,
                                **_writer_kwargs(src))
        if merge:  # another version: copy the originals into the new layout first (videos not re-encoded)
            for e in progress(range(src.num_episodes), desc="copy originals", unit="episode"):
                writer.add_episode_from(src, e, info={"augmentation": "none", "source_episode": int(e)})
    frames = 0
    try:
        for e in progress(episodes, desc=desc, unit="episode"):
            keep = keep_fn(e) if keep_fn else None
            frames += _copy_frames(src, writer, e, transform, keep)
            writer.save_episode({**_invariant_info(src, e), **info_fn(e)})
        writer.finalize()
    except BaseException:
        writer.abort()
        raise
    return frames


_INVARIANT_INFO = ("success", "score", "retries")
"""Per-episode facts that mirroring or speeding up does not change (copied to the new episode)."""


def _invariant_info(src: Any, episode: int) -> dict[str, Any]:
    info = src.episode_info(episode)
    return {k: info[k] for k in _INVARIANT_INFO if info.get(k) is not None}


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (pass overwrite=True / --overwrite to replace it)")


def _check_selection(src_root: Path, episodes: list[int], merge: bool) -> None:
    if not episodes and not merge:
        raise ValueError(f"{src_root}: ratio selects no episode, so the output would be empty "
                         f"(raise --ratio or pass --merge)")


def _finish(aug_root: Path, out: Path, overwrite: bool) -> Path:
    """Move the finished dataset to `out` (replacing it only when `overwrite`)."""
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (pass overwrite=True / --overwrite to replace it)")
    swap_into(aug_root, out)  # atomic exchange: `out` never stops existing
    return out


def mirror_dataset(src_root: str | os.PathLike[str], out: str | os.PathLike[str], *,
                   config: MirrorConfig | None = None, overwrite: bool = False,
                   format: str | None = None) -> AugmentResult:
    """Write the mirrored copy of a fraction `config.ratio` of the episodes of `src_root` to `out`
    (with `config.merge`, after every original episode), in the source's LeRobot version unless `format`
    ("v3.0" or "v2.1") says otherwise. Statistics are recomputed by the writer."""
    cfg = config or MirrorConfig()
    src_root, out = Path(src_root), Path(out)
    _check_out(out, overwrite)
    src = open_dataset(src_root)
    state_spec = src.features.get(STATE_KEY) or src.features.get(ACTION_KEY)
    if state_spec is None:
        raise KeyError(f"{src_root}: dataset has neither 'observation.state' nor 'action'; nothing to mirror")
    dim = int(state_spec["shape"][-1])
    if dim % 2:
        raise ValueError(f"{src_root}: state/action has {dim} values; a dual-arm layout needs an even number")
    signs = load_sign_map(cfg.signs if cfg.signs is not None else cfg.robot, arm_dim=dim // 2)
    camera_map = resolve_camera_map(src.camera_keys, cfg.camera_map if cfg.camera_map is not None
                                    else load_camera_map(cfg.robot))
    arm_features = [n for n in cfg.arm_features if n in src.features]
    for name in arm_features:
        shape = list(src.features[name]["shape"])
        if shape != [dim]:
            raise ValueError(f"{src_root}: feature {name!r} has shape {shape}, expected [{dim}] to mirror it "
                             f"with the arm layout")
    env_mode = cfg.environment_state
    has_env = ENV_KEY in src.features
    if env_mode == "drop" and cfg.merge and has_env:
        raise ValueError("environment_state='drop' cannot be merged with originals that have it; use 'poses' "
                         "or 'keep', or do not merge")
    if has_env and env_mode == "keep":
        log.warning("%s: observation.environment_state is copied unmirrored (its layout is task-specific; "
                    "use environment_state='poses' for object poses)", src_root)
    env_dim = int(src.features[ENV_KEY]["shape"][-1]) if has_env else 0
    if has_env and env_mode == "poses" and env_dim % 7:
        raise ValueError(f"{src_root}: {ENV_KEY} has {env_dim} values, not 7 per object (x, y, z, qw, qx, qy, qz) "
                         f"as 'poses' mirroring expects; give the task's own mirror (environment_state='custom'; "
                         f"`chi0 data mirror --env-state sim` for simulator data)")

    def transform(arrays: dict[str, Any]) -> dict[str, Any]:
        out = mirror_frame(arrays, signs, camera_map, arm_features)
        if has_env and env_mode == "poses":
            out[ENV_KEY] = mirror_poses(arrays[ENV_KEY])
        elif has_env and env_mode == "custom":
            out[ENV_KEY] = _custom_env_mirror(cfg.environment_state_mirror, np.asarray(arrays[ENV_KEY]), src_root)
        elif has_env and env_mode == "drop":
            out.pop(ENV_KEY, None)
        if cfg.swap_task_words:
            out["task"] = np.asarray([mirror_task(str(t)) for t in arrays["task"]], dtype=object)
        return out

    drop = (ENV_KEY,) if env_mode == "drop" else ()
    return _augment(src, src_root, out, overwrite, cfg.ratio, cfg.seed, cfg.merge, "augment.mirror",
                    transform=transform, keep_fn=None,
                    info_fn=lambda e: {**(cfg.episode_info(src.episode_info(e), signs) if cfg.episode_info else {}),
                                       "augmentation": "mirror", "source_episode": int(e)}, desc="mirror",
                    drop=drop, format=format, extra={"signs": signs.tolist(), "robot": str(cfg.robot),
                                      "camera_map": {camera_name(k): camera_name(v) for k, v in camera_map.items()},
                                      "environment_state": env_mode if has_env else None})


def _custom_env_mirror(fn: Callable[[np.ndarray], np.ndarray], rows: np.ndarray, root: Path) -> np.ndarray:
    """A caller's environment_state mirror, held to the dataset's feature: same shape and dtype back."""
    out = np.asarray(fn(rows))
    if out.shape != rows.shape:
        raise ValueError(f"{root}: environment_state_mirror turned {ENV_KEY} rows of shape {rows.shape} into "
                         f"{out.shape}; it must keep the shape")
    return out.astype(rows.dtype, copy=False)


@dataclass(frozen=True)
class TimeScaleConfig:
    """`factor`: keep every N-th frame (N >= 2); `ratio`: fraction of episodes sped up."""

    factor: int = 2
    ratio: float = 0.5
    merge: bool = False
    seed: int = 0

    def __post_init__(self) -> None:  # a TimeScaleConfig that exists is a valid one (chi0.utils.config)
        check_factor(self.factor)


def time_scale_dataset(src_root: str | os.PathLike[str], out: str | os.PathLike[str], *,
                       config: TimeScaleConfig | None = None, overwrite: bool = False,
                       format: str | None = None) -> AugmentResult:
    """Write sped-up copies (every `factor`-th frame, timestamps at the original fps) of a fraction
    `ratio` of the episodes of `src_root` to `out`; with `merge`, after every original episode. The
    source's LeRobot version is kept unless `format` ("v3.0" or "v2.1") says otherwise."""
    cfg = config or TimeScaleConfig()  # validated when built
    src_root, out = Path(src_root), Path(out)
    _check_out(out, overwrite)
    src = open_dataset(src_root)
    return _augment(src, src_root, out, overwrite, cfg.ratio, cfg.seed, cfg.merge, "augment.time_scale",
                    transform=lambda f: f,
                    keep_fn=lambda e: time_scale_indices(int(src.episode_lengths[e]), cfg.factor),
                    info_fn=lambda e: {"augmentation": "time_scale", "source_episode": int(e),
                                       "time_scale_factor": int(cfg.factor)},
                    desc=f"time-scale x{cfg.factor}", format=format, extra={"factor": int(cfg.factor)})


def _augment(src: Any, src_root: Path, out: Path, overwrite: bool, ratio: float, seed: int, merge: bool,
             job: str, *, transform, keep_fn, info_fn, desc: str, extra: dict[str, Any],
             drop: tuple[str, ...] = (), format: str | None = None) -> AugmentResult:
    """Augment a `ratio` of the episodes into a temporary sibling, move it to `out`, report."""
    episodes = choose_episodes(src.num_episodes, ratio, seed)
    _check_selection(src_root, episodes, merge)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = make_temp_dir(out)  # PID-named; leftovers of killed runs are removed first
    aug_root = tmp / "augmented"
    try:
        frames = _write_augmented(src, aug_root, episodes, transform=transform, keep_fn=keep_fn, info_fn=info_fn,
                                  desc=desc, merge=merge, drop=drop, format=format)
        _finish(aug_root, out, overwrite)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result = AugmentResult(out, episodes, len(episodes) + (src.num_episodes if merge else 0),
                           frames + (src.num_frames if merge else 0),
                           {**extra, "format": output_version(format, src.version)})
    _report(job, src_root, result, merge, ratio=ratio)
    return result


def _report(job: str, src_root: Path, result: AugmentResult, merge: bool, **figures: Any) -> None:
    payload = {"source": str(src_root), "out": str(result.out), "merge": merge,
               "augmented_source_episodes": result.source_episodes, "num_episodes": result.num_episodes,
               "num_frames": result.num_frames, **figures, **result.extra}
    write_result(result.out.parent / f"{result.out.name}.{job.split('.')[-1]}.json", job, payload)
    print(summary_line(job, augmented=len(result.source_episodes), episodes=result.num_episodes,
                       frames=result.num_frames, out=str(result.out)))
