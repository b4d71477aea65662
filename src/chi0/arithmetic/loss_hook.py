"""Validation loss for any checkpoint format through a user function: `chi0 merge --loss module:function`.

chi0 can compute the validation loss of its own policy; for everyone else's (LeRobot ACT, π0, SmolVLA,
openpi ports, ...) the user names a function and chi0 keeps everything else:

- the fixed validation batches (drawn once from `--val` with the validation seed, LeRobot item layout:
  `observation.state`, `observation.images.<cam>` float CHW in [0, 1], `action` `[B, H, A]`,
  `action_is_pad`, `task`, ...), so every candidate and every mix is scored on the same examples;
- the fixed noise and flow time per batch (`LossContext.noise`, `.time`), for policies whose loss is
  stochastic (flow matching, diffusion); a deterministic policy ignores them;
- the α search (every strategy) and the streaming merge of the files.

The function's signature:

    def loss(state: dict[str, torch.Tensor], batches: list[dict], context: LossContext) -> float | Tensor

`state` is the candidate's or the mix's flat state dict in the checkpoint's own tensor names, plus its
normalisation statistics under `@stats/<file>/<key>` (mixed as the merged file's will be; see
`LossContext.split`). Return the mean loss over `batches`. Return a differentiable scalar tensor (computed
from `state`'s tensors, e.g. with `torch.func.functional_call`) and the gradient-descent strategies work too.
`context.cache` is a dict kept across calls, for the model built once from `context.checkpoint`.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from chi0.arithmetic.evaluator import STATS_PREFIX, State, fixed_batches, fixed_noise_and_time
from chi0.data import ChunkDataset

LossFunction = Callable[[dict[str, torch.Tensor], list[dict[str, Any]], "LossContext"], Any]


@dataclass
class LossContext:
    """What a loss function gets besides the state and the batches."""

    checkpoint: Path  # the first candidate: where the architecture / config comes from
    format: str  # "chi0" | "lerobot" | "safetensors"
    batch_indices: list[int]  # which fixed batches these are (into all of them)
    noise: list[torch.Tensor | None]  # fixed flow noise per batch, shaped like batch["action"]
    time: list[torch.Tensor | None]  # fixed flow time per batch, [B]
    seed: int = 0
    cache: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def split(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, dict[str, torch.Tensor]]]:
        """`(weights, {statistics file: {key: tensor}})` of a state."""
        weights: dict[str, torch.Tensor] = {}
        stats: dict[str, dict[str, torch.Tensor]] = {}
        for key, t in state.items():
            if key.startswith(STATS_PREFIX):
                fname, _, skey = key[len(STATS_PREFIX):].partition("/")
                stats.setdefault(fname, {})[skey] = t
            else:
                weights[key] = t
        return weights, stats


def load_loss_function(spec: str) -> LossFunction:
    """`package.module:function` or `path/to/file.py:function` → the function (clear errors otherwise)."""
    target, sep, name = spec.rpartition(":")
    if not sep or not target or not name:
        raise ValueError(f"--loss {spec!r}: expected MODULE:FUNCTION (e.g. chi0.arithmetic.lerobot_act:act_loss)")
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_file():
            raise FileNotFoundError(f"--loss {spec!r}: {path} not found")
        mod_spec = importlib.util.spec_from_file_location(f"chi0_loss_{path.stem}", path)
        assert mod_spec is not None and mod_spec.loader is not None
        module = importlib.util.module_from_spec(mod_spec)
        mod_spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(target)
        except ModuleNotFoundError as exc:
            raise ValueError(f"--loss {spec!r}: cannot import {target!r} ({exc})") from None
    fn = getattr(module, name, None)
    if not callable(fn):
        raise ValueError(f"--loss {spec!r}: {target} has no function {name!r}")
    return fn


def _num(x: Any, spec: str) -> float:
    value = float(x.detach()) if isinstance(x, torch.Tensor) else float(x)
    if value != value:
        raise ValueError(f"loss function {spec}: returned NaN")
    return value


class HookLossEvaluator:
    """`LossEvaluator` that scores states with a user loss function on fixed batches, noise and time."""

    def __init__(self, fn: LossFunction, batches: Sequence[Mapping[str, Any]], *, checkpoint: str | os.PathLike[str],
                 format: str, seed: int = 0, name: str = "") -> None:
        self.fn = fn
        self.name = name or getattr(fn, "__qualname__", repr(fn))
        self.batches = [dict(b) for b in batches]
        if not self.batches:
            raise ValueError("validation: need at least one batch")
        # Same draws as TorchLossEvaluator: flow noise/time from `seed + 1000·i` (uniform time; the hook's
        # model may map it onto its own schedule).
        self.noise_time = [fixed_noise_and_time(torch.nn.Module(), b, seed + 1000 * i)
                           for i, b in enumerate(self.batches)]
        self.checkpoint = Path(checkpoint)
        self.format = format
        self.seed = seed
        self.cache: dict[str, Any] = {}
        self.calls = 0

    @property
    def num_batches(self) -> int:
        return len(self.batches)

    def _context(self, idx: list[int]) -> LossContext:
        return LossContext(self.checkpoint, self.format, idx, [self.noise_time[i][0] for i in idx],
                           [self.noise_time[i][1] for i in idx], self.seed, self.cache)

    def _indices(self, batches: Sequence[int] | None) -> list[int]:
        idx = list(range(self.num_batches)) if batches is None else [int(i) % self.num_batches for i in batches]
        if not idx:
            raise ValueError("validation: empty batch selection")
        return idx

    def loss(self, state: State, batches: Sequence[int] | None = None) -> float:
        self.calls += 1
        idx = self._indices(batches)
        with torch.no_grad():
            return _num(self.fn(dict(state), [self.batches[i] for i in idx], self._context(idx)), self.name)

    def loss_and_grad(self, state: State, batches: Sequence[int] | None = None
                      ) -> tuple[float, dict[str, torch.Tensor]]:
        self.calls += 1
        idx = self._indices(batches)
        leaves = {k: (t.detach().clone().requires_grad_(True)
                      if t.is_floating_point() and not k.startswith(STATS_PREFIX) else t)
                  for k, t in state.items()}
        with torch.enable_grad():
            out = self.fn(leaves, [self.batches[i] for i in idx], self._context(idx))
            if not isinstance(out, torch.Tensor) or not out.requires_grad:
                raise ValueError(f"loss function {self.name}: the gradient-descent strategies need it to return a "
                                 "differentiable torch scalar computed from the state's tensors "
                                 "(e.g. with torch.func.functional_call); it returned "
                                 f"{type(out).__name__}")
            out.backward()
        grads = {k: t.grad.detach() for k, t in leaves.items()
                 if isinstance(t, torch.Tensor) and t.requires_grad and t.grad is not None}
        return _num(out, self.name), grads


def checkpoint_batch_spec(checkpoint: str | os.PathLike[str]) -> tuple[int | None, list[str] | None]:
    """(chunk length, camera keys) a checkpoint's config declares: chi0 (`chunk_length`, `cameras`),
    LeRobot (`chunk_size`, VISUAL `input_features`) or openpi-style (`action_horizon`)."""
    import json

    path = Path(checkpoint)
    config_path = path / "config.json" if path.is_dir() else path.with_name("config.json")
    if not config_path.is_file():
        return None, None
    try:
        cfg = json.loads(config_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{config_path}: not valid JSON ({exc})") from None
    policy = cfg.get("policy", cfg) if isinstance(cfg.get("policy"), dict) else cfg
    length = next((policy[k] for k in ("chunk_length", "chunk_size", "action_horizon") if k in policy), None)
    cams = None
    if isinstance(policy.get("cameras"), list):
        cams = list(policy["cameras"])
    elif isinstance(policy.get("input_features"), dict):
        cams = [k for k, v in policy["input_features"].items() if isinstance(v, dict) and v.get("type") == "VISUAL"]
    return (int(length) if length is not None else None), cams


def hook_evaluator(spec: str | LossFunction, checkpoint: str | os.PathLike[str], val_root: str | os.PathLike[str], *,
                   format: str, chunk_length: int | None = None, batch_size: int = 32, num_batches: int = 8,
                   seed: int = 0) -> HookLossEvaluator:
    """The evaluator of `chi0 merge --loss`: fixed batches of `val_root` cut to the checkpoint's chunk length
    (or `chunk_length`) with its cameras, scored by the loss function `spec`."""
    fn = load_loss_function(spec) if isinstance(spec, str) else spec
    length, cams = checkpoint_batch_spec(checkpoint)
    length = chunk_length or length
    if length is None:
        raise ValueError(f"{checkpoint}: config.json names no chunk length (chunk_length / chunk_size / "
                         "action_horizon); pass chunk_length (--chunk-length)")
    ds = ChunkDataset(val_root, chunk_length=int(length), camera_keys=cams)
    if len(ds) == 0:
        raise ValueError(f"{val_root}: validation dataset has no frames")
    batches = fixed_batches(ds, batch_size=batch_size, num_batches=num_batches, seed=seed)
    return HookLossEvaluator(fn, batches, checkpoint=checkpoint, format=format, seed=seed,
                             name=spec if isinstance(spec, str) else "")
