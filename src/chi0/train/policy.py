"""`train_policy`: a `FlowMatchingPolicy` from a LeRobot dataset folder, via `fit`.

It reads the dataset's features to size the policy (state/action/environment-state
widths, cameras and their image shape, fps), holds out whole episodes for the
validation loss, computes normalisation stats over the training episodes (chunk-level
for delta actions), switches on advantage conditioning when the dataset carries an
`advantage_indicator` column (or "…, Advantage: positive|negative" task prompts), and
writes a checkpoint that `chi0.policy.load_policy(out_dir)` serves.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chi0.data import BatchedChunks, ChunkDataset, compute_stats, open_dataset
from chi0.keys import ACTION_KEY, ACTION_PAD_KEY, ENV_KEY, INDICATOR_KEY, STATE_KEY, camera_key, split_task
from chi0.policy import load_state_dict
from chi0.policy.model import FlowMatchingPolicy
from chi0.train.config import TrainConfig
from chi0.train.fit import FitResult, fit
from chi0.utils import get_logger

log = get_logger(__name__)


def split_episodes(num_episodes: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Random whole-episode split; at least one validation episode when asked for and possible."""
    if val_fraction <= 0 or num_episodes < 2:
        return list(range(num_episodes)), []
    n_val = min(num_episodes - 1, max(1, round(num_episodes * val_fraction)))
    perm = np.random.default_rng(seed).permutation(num_episodes)
    return sorted(int(e) for e in perm[n_val:]), sorted(int(e) for e in perm[:n_val])


def _feature_dim(features: dict[str, Any], key: str, root: Path) -> int:
    if key not in features:
        raise KeyError(f"{root}: dataset has no {key!r} feature (features: {sorted(features)})")
    shape = features[key]["shape"]
    if len(shape) != 1:
        raise ValueError(f"{root}: feature {key!r} must be 1-D, has shape {shape}")
    return int(shape[0])


def policy_stats(chunks: Any, train_episodes: list[int], config: TrainConfig, keys: list[str]
                 ) -> dict[str, dict[str, np.ndarray]]:
    """Stats of state / env-state / action over the training frames (chunk deltas for delta actions)."""
    ds = chunks.dataset
    cols = ds.columns()
    starts = ds.episode_from_index
    idx = np.concatenate([np.arange(starts[e], starts[e + 1]) for e in train_episodes])
    arrays = {k: np.asarray(cols[k])[idx].astype(np.float32) for k in keys}
    pcfg = config.policy
    if pcfg.action_mode == "delta":
        plain = ChunkDataset(ds, pcfg.chunk_length, camera_keys=[], episodes=train_episodes)
        rng = np.random.default_rng(config.seed)
        pick = rng.choice(len(plain), size=min(len(plain), config.stats_samples), replace=False)
        mask = np.ones(pcfg.action_dim, np.float32) if pcfg.delta_mask is None else \
            np.asarray(pcfg.delta_mask, np.float32)
        deltas = []
        for i in pick:
            item = plain[int(i)]
            a = item[ACTION_KEY].numpy()
            s = item[STATE_KEY].numpy().reshape(-1)[: pcfg.action_dim]
            deltas.append((a - mask * s)[~item[ACTION_PAD_KEY].numpy()])
        arrays[ACTION_KEY] = np.concatenate(deltas).astype(np.float32)
    stats = compute_stats(arrays, features=keys)
    return {k: {n: np.asarray(v, np.float32) for n, v in per.items() if n != "count"} for k, per in stats.items()}


def init_from_checkpoint(model: torch.nn.Module, folder: str | os.PathLike[str]) -> dict[str, list[str]]:
    """Copy a pretrained checkpoint's weights into `model` before fine-tuning.

    Every tensor both share must have the same shape (else an error names it and both shapes);
    tensors only the new model has (e.g. an indicator embedding the base lacked) keep their
    initialisation and are logged. Fine-tunes of one base stay in one basin, which is what makes
    their weights mergeable (Model Arithmetic).
    """
    base = load_state_dict(folder)
    own = model.state_dict()
    mismatched = [f"{k}: base {tuple(base[k].shape)} vs model {tuple(v.shape)}" for k, v in own.items()
                  if k in base and base[k].shape != v.shape]
    if mismatched:
        raise ValueError(f"{folder}: init_checkpoint does not fit this model: {mismatched[0]}"
                         + (f" (+{len(mismatched) - 1} more)" if len(mismatched) > 1 else ""))
    shared = {k: base[k] for k in own if k in base}
    model.load_state_dict({**own, **shared})
    report = {"loaded": sorted(shared), "kept_init": sorted(set(own) - set(base)),
              "ignored": sorted(set(base) - set(own))}
    log.info("initialised from %s: %d tensors loaded, %d kept their init (%s), %d ignored", folder,
             len(report["loaded"]), len(report["kept_init"]), ", ".join(report["kept_init"][:4]),
             len(report["ignored"]))
    return report


def build_policy_for_dataset(dataset_root: str | os.PathLike[str], config: TrainConfig
                             ) -> tuple[FlowMatchingPolicy, Any, Any, dict[str, Any]]:
    """Size a policy for the dataset; returns (model, train ChunkDataset, val ChunkDataset | None, info)."""
    root = Path(dataset_root)
    ds = open_dataset(root)
    feats = ds.features
    sized: dict[str, Any] = {
        "state_dim": _feature_dim(feats, STATE_KEY, root), "action_dim": _feature_dim(feats, ACTION_KEY, root),
        "env_state_dim": _feature_dim(feats, ENV_KEY, root) if (config.use_environment_state and ENV_KEY in feats)
        else 0}
    cams = list(ds.camera_keys) if config.cameras is None else [
        camera_key(c) for c in config.cameras]
    missing = [c for c in cams if c not in ds.camera_keys]
    if missing:
        raise KeyError(f"{root}: cameras {missing} not in the dataset (cameras: {ds.camera_keys})")
    sized["cameras"] = cams
    if cams:
        h, w, c = (int(x) for x in feats[cams[0]]["shape"])
        for cam in cams[1:]:
            if [int(x) for x in feats[cam]["shape"]] != [h, w, c]:
                raise ValueError(f"{root}: camera {cam!r} has shape {feats[cam]['shape']}, expected the same as "
                                 f"{cams[0]!r} ({[h, w, c]})")
        sized["image_shape"] = [c, h, w]
    sized["control_rate_hz"] = float(ds.fps)
    base_tasks = sorted({split_task(t)[0] for t in ds.tasks})
    sized["tasks"] = base_tasks
    suffixed = any(split_task(t)[1] is not None for t in ds.tasks)
    has_indicator = INDICATOR_KEY in feats
    if config.advantage == "on" and not (has_indicator or suffixed):
        raise KeyError(f"{root}: advantage='on' but the dataset has no {INDICATOR_KEY!r} column and no "
                       f"', Advantage: ...' task prompts")
    sized["advantage_conditioned"] = config.advantage == "on" or (config.advantage == "auto" and
                                                                    (has_indicator or suffixed))
    pcfg = dataclasses.replace(config.policy, **sized)  # validated as a whole when built

    train_eps, val_eps = split_episodes(ds.num_episodes, config.val_fraction, config.seed)
    if config.val_dataset:
        train_eps, val_eps = list(range(ds.num_episodes)), []
    train = ChunkDataset(ds, pcfg.chunk_length, camera_keys=cams, episodes=train_eps)
    val = None
    if config.val_dataset:
        val = ChunkDataset(config.val_dataset, pcfg.chunk_length, camera_keys=cams)
    elif val_eps:
        val = ChunkDataset(ds, pcfg.chunk_length, camera_keys=cams, episodes=val_eps)
    keys = [STATE_KEY, ACTION_KEY] + ([ENV_KEY] if pcfg.env_state_dim else [])
    stats = policy_stats(train, train_eps, dataclasses.replace(config, policy=pcfg), keys)
    torch.manual_seed(config.seed)  # the initial weights follow the seed, not whatever ran before in this process
    model = FlowMatchingPolicy(pcfg, stats)
    if config.init_checkpoint:
        init_from_checkpoint(model, config.init_checkpoint)
    info = {"dataset": str(root), "train_episodes": train_eps, "val_episodes": val_eps,
            "val_dataset": config.val_dataset, "num_train_items": len(train),
            "num_val_items": 0 if val is None else len(val)}
    return model, train, val, info


def train_policy(dataset_root: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                 config: TrainConfig | None = None) -> FitResult:
    """Train the built-in chunk policy on a dataset folder; `out_dir` becomes a loadable checkpoint."""
    cfg = config or TrainConfig()
    model, train, val, info = build_policy_for_dataset(dataset_root, cfg)
    log.info("training %s policy on %s: %d train / %d val items, advantage_conditioned=%s",
             model.config.image_encoder if model.config.cameras else "state", dataset_root, info["num_train_items"],
             info["num_val_items"], model.config.advantage_conditioned)
    extra = {"dataset": info["dataset"], "train_episodes": info["train_episodes"],
             "val_episodes": info["val_episodes"], "train_config": cfg.to_json(),
             # a camera policy that also reads simulator object poses saw what a robot cannot
             "privileged_state": bool(model.config.cameras) and model.config.env_state_dim > 0}

    def save(m: Any, folder: Path) -> Any:
        return m.save_checkpoint(folder, extra=extra)

    # batches gathered whole (one numpy gather per column) rather than item by item and collated
    return fit(model, BatchedChunks(train), config=cfg, out_dir=out_dir,
               val_data=None if val is None else BatchedChunks(val), save_fn=save,
               extra_result={"dataset": info["dataset"], "num_train_items": info["num_train_items"],
                             "num_val_items": info["num_val_items"],
                             "advantage_conditioned": model.config.advantage_conditioned})
