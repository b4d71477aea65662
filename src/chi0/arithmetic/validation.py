"""Candidates in memory and the validation evaluator for chi0 checkpoints.

α search needs every candidate's weights at hand (a mix is evaluated many times): they are
memory-mapped from the checkpoint files, so they occupy the page cache, not anonymous memory,
and the kernel may drop and re-read them. The final merge is streamed from disk. Statistics files are included in the state under
`@stats/` so a mix of statistics is what the model normalises with during validation.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch

from chi0.arithmetic.checkpoint import Checkpoint, open_checkpoint
from chi0.arithmetic.evaluator import STATS_PREFIX, TorchLossEvaluator, fixed_batches
from chi0.arithmetic.loss_hook import hook_evaluator
from chi0.arithmetic.strategies import MergeProblem
from chi0.data import ChunkDataset
from chi0.policy import load_checkpoint


def load_candidate_state(ck: Checkpoint | str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """Every weight tensor (read-only, memory-mapped), plus statistics: chi0's as `@stats/<feature>/<stat>`,
    LeRobot processor state files' as `@stats/<file name>/<key>`."""
    ck = ck if isinstance(ck, Checkpoint) else open_checkpoint(ck)
    state: dict[str, torch.Tensor] = {}
    for name in ck.weight_files:
        state.update(ck.file(name).mapped())
    for name in ck.stats_files:
        prefix = STATS_PREFIX if ck.format == "chi0" else f"{STATS_PREFIX}{name}/"
        for key, t in ck.file(name).mapped().items():
            state[f"{prefix}{key}"] = t
    return state


def chi0_evaluator(checkpoint: str | os.PathLike[str], val_root: str | os.PathLike[str], *,
                   batch_size: int = 32, num_batches: int = 8, seed: int = 0) -> TorchLossEvaluator:
    """Evaluator of chi0 FlowMatchingPolicy weights on fixed batches of the dataset `val_root`.

    The model architecture comes from `checkpoint` (any candidate: they share it); batches are
    the first `num_batches` of a loader shuffled with `seed`.
    """
    model = load_checkpoint(checkpoint)
    cfg = model.config
    ds = ChunkDataset(val_root, chunk_length=cfg.chunk_length, camera_keys=list(cfg.cameras))
    if len(ds) == 0:
        raise ValueError(f"{val_root}: validation dataset has no frames")
    batches = fixed_batches(ds, batch_size=batch_size, num_batches=num_batches, seed=seed)
    return TorchLossEvaluator(model, batches, seed=seed)


def build_problem(candidates: Sequence[str | os.PathLike[str] | Checkpoint], *,
                  val: str | os.PathLike[str] | None = None, evaluator=None, batch_size: int = 32,
                  num_batches: int = 8, seed: int = 0, accumulate: torch.dtype = torch.float64,
                  loss=None, chunk_length: int | None = None) -> MergeProblem:
    """A `MergeProblem` over `candidates`: states loaded, evaluator built from `val` unless one is given —
    with the loss function `loss` (`module:function` or a callable, any format; see `loss_hook`), else
    chi0's own loss (chi0 checkpoints)."""
    ckpts = [c if isinstance(c, Checkpoint) else open_checkpoint(c) for c in candidates]
    if evaluator is None and val is not None and loss is not None:
        evaluator = hook_evaluator(loss, ckpts[0].path, val, format=ckpts[0].format, chunk_length=chunk_length,
                                   batch_size=batch_size, num_batches=num_batches, seed=seed)
    elif evaluator is None and val is not None:
        if ckpts[0].format != "chi0":
            raise ValueError(f"{ckpts[0].path}: chi0 computes validation loss for chi0 checkpoints itself; "
                             f"for this {ckpts[0].format} checkpoint name a loss function with --loss "
                             "MODULE:FUNCTION (LeRobot ACT: chi0.arithmetic.lerobot_act:act_loss), or use "
                             "strategy average or manual")
        evaluator = chi0_evaluator(ckpts[0].path, val, batch_size=batch_size, num_batches=num_batches, seed=seed)
    states = [load_candidate_state(ck) for ck in ckpts]
    names = [Path(ck.path).name for ck in ckpts]
    if len(set(names)) < len(names):
        names = [str(ck.path) for ck in ckpts]
    return MergeProblem(states, evaluator, names=names, accumulate=accumulate)
