"""Validation-driven merges of openpi JAX checkpoints: a JAX loss hook, `chi0 merge --loss MODULE:FUNCTION`.

chi0 keeps what makes the α search sound — the fixed validation batches (drawn once from `--val` with the
validation seed), the fixed flow noise, time and PRNG key per batch, every strategy's search, the float64
mix and the streaming merge — and asks the user's function for one number:

    def loss(params, batches, context) -> jax scalar

- `params` — the candidate's or the mix's params tree exactly as openpi's `restore_params` returns it: the
  nested dict inside `{"params": ...}`, without the `value` leaf suffix `nnx.State` adds, arrays in their own
  dtype (bf16 stays bf16), so `train_config.model.load(params)` builds the model;
- `batches` — the fixed batches in LeRobot's item layout as numpy arrays (`observation.state`,
  `observation.images.<cam>` float CHW in [0, 1], `action` `[B, H, A]`, `action_is_pad`, `task` strings…);
- `context` — `JaxLossContext`: the first candidate's step folder, `norm_stats` (this state's α-mixed
  `assets/<asset_id>/norm_stats.json`, as numpy arrays), `keys` (one fixed `jax.random` key per batch, as the
  reference scores every mix with one fixed key), `noise`/`time` per batch, `batch_indices`, `cache`.

Return a JAX scalar computed with `jax.numpy` from `params` and every strategy works: gradient descent takes
`jax.grad` of it with respect to the mixing weights α (the mix Σ αᵢθᵢ is built inside the differentiated
function, in float32 and cast to each leaf's dtype) and then applies the reference's softmax Jacobian and Adam
update (`chi0.arithmetic.strategies.gradient_descent`). Losses that choose α (and the reported merged losses)
are of the float64 mix the merged `params/` will hold.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chi0.arithmetic.array_mix import is_mixed, mix_or_copy
from chi0.arithmetic.evaluator import FixedBatches, fixed_batches, fixed_noise_and_time
from chi0.arithmetic.loss_hook import load_loss_function
from chi0.arithmetic.orbax_io import OrbaxCheckpoint, restore_params
from chi0.arithmetic.stats_mix import mix_norm_stats, read_norm_stats
from chi0.arithmetic.strategies import MergeProblem
from chi0.data import ChunkDataset

JaxLossFunction = Callable[[dict[str, Any], list[dict[str, Any]], "JaxLossContext"], Any]
NormStats = dict[str, dict[str, dict[str, np.ndarray | None]]]  # asset id -> feature -> stat -> array


@dataclass
class JaxLossContext:
    """What a JAX loss function gets besides the params and the batches."""

    checkpoint: Path  # the first candidate's step folder (its assets/, for the config the user keeps elsewhere)
    norm_stats: NormStats  # this state's α-mixed assets/<asset_id>/norm_stats.json
    batch_indices: list[int]
    keys: list[Any]  # a fixed jax.random key per batch
    noise: list[np.ndarray | None]  # fixed flow noise per batch, shaped like batch["action"]
    time: list[np.ndarray | None]  # fixed flow time per batch, [B]
    seed: int = 0
    cache: dict[str, Any] = field(default_factory=dict)
    format: str = "openpi"


def hook_keypath(ck: OrbaxCheckpoint) -> Callable[[tuple[str, ...]], tuple[str, ...]]:
    """Stored key path → the key path of the tree the hook sees (openpi's `restore_params` view)."""
    paths = [leaf.keypath for leaf in ck.leaves]
    drop_head = all(len(p) > 1 and p[0] == "params" for p in paths)
    drop_tail = all(len(p) > 1 + drop_head and p[-1] == "value" for p in paths)
    return lambda p: p[int(drop_head): len(p) - int(drop_tail)]


def nest(items: Mapping[tuple[str, ...], Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for path, value in items.items():
        node = out
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = value
    return out


def _numpy_batch(batch: Mapping[str, Any]) -> dict[str, Any]:
    import torch

    return {k: (v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


class JaxHookEvaluator(FixedBatches):
    """Scores openpi params trees with a user JAX loss on fixed batches, keys, noise and time."""

    def __init__(self, fn: JaxLossFunction, batches: Sequence[Mapping[str, Any]], ck: OrbaxCheckpoint, *,
                 seed: int = 0, name: str = "") -> None:
        import torch

        self.fn, self.name = fn, name or getattr(fn, "__qualname__", repr(fn))
        self.batches = [_numpy_batch(b) for b in batches]
        if not self.batches:
            raise ValueError("validation: need at least one batch")
        self.noise_time = []
        for i, b in enumerate(batches):
            noise, t = fixed_noise_and_time(torch.nn.Module(), b, seed + 1000 * i)
            self.noise_time.append((None if noise is None else noise.numpy(), None if t is None else t.numpy()))
        self.ck, self.seed = ck, seed
        self._path = hook_keypath(ck)
        self.cache: dict[str, Any] = {}
        self.calls = 0

    def _context(self, idx: list[int], norm_stats: NormStats) -> JaxLossContext:
        import jax  # optional extra chi0[jax]

        keys = [jax.random.key(self.seed + 1000 * i) for i in idx]
        return JaxLossContext(self.ck.path, norm_stats, idx, keys, [self.noise_time[i][0] for i in idx],
                              [self.noise_time[i][1] for i in idx], self.seed, self.cache)

    def tree(self, arrays: Mapping[str, Any]) -> dict[str, Any]:
        return nest({self._path(leaf.keypath): arrays[leaf.key] for leaf in self.ck.leaves})

    def _value(self, out: Any) -> float:
        try:
            value = float(np.asarray(out))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"loss function {self.name}: expected a scalar, got {type(out).__name__} ({exc})") from None
        if value != value:
            raise ValueError(f"loss function {self.name}: returned NaN")
        return value

    def loss(self, state: Mapping[str, Any], batches: Sequence[int] | None = None) -> float:
        """Mean loss of `state` (`{"arrays": {key: array}, "norm_stats": ...}`) over `batches` (None: all)."""
        self.calls += 1
        idx = self._indices(batches)
        out = self.fn(self.tree(state["arrays"]), [self.batches[i] for i in idx],
                      self._context(idx, state["norm_stats"]))
        return self._value(out)

    def loss_and_alpha_grad(self, candidates: Sequence[Mapping[str, Any]], alpha: Sequence[float],
                            norm_stats: NormStats, batches: Sequence[int] | None = None) -> tuple[float, np.ndarray]:
        """Loss of the mix Σ αᵢθᵢ and ∂L/∂α by `jax.grad` (`candidates`: jax arrays per key)."""
        import jax  # optional extra chi0[jax]
        import jax.numpy as jnp

        self.calls += 1
        idx = self._indices(batches)
        leaves = self.ck.leaves
        data, ctx = [self.batches[i] for i in idx], self._context(idx, norm_stats)

        def merged_loss(a: Any) -> Any:
            mixed = {}
            for leaf in leaves:
                parts = [c[leaf.key] for c in candidates]
                mixed[leaf.key] = mixed_leaf(parts)(a) if is_mixed(leaf.dtype) else parts[0]
            return self.fn(self.tree(mixed), data, ctx)

        try:
            value, grad = jax.value_and_grad(merged_loss)(jnp.asarray(np.asarray(alpha), dtype=jnp.float32))
        except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError, TypeError) as exc:
            raise ValueError(f"loss function {self.name}: the gradient-descent strategies need it to return a JAX "
                             "scalar computed with jax.numpy from the params (no float()/np.asarray on them): "
                             f"{type(exc).__name__}: {str(exc).splitlines()[0]}") from None
        return self._value(value), np.asarray(grad, dtype=np.float64)


def mixed_leaf(parts: Sequence[Any]) -> Callable[[Any], Any]:
    """a ↦ Σ aᵢ partsᵢ (float32, cast to the leaf's dtype), differentiable in a with the reference's gradient
    ∂L/∂aₖ = ⟨∂L/∂θ, θₖ⟩ — a custom VJP, so that the backward pass keeps the candidates themselves as its
    residuals instead of a float32 copy of each (n × 2 model sizes for bf16 leaves)."""
    import jax  # optional extra chi0[jax]
    import jax.numpy as jnp

    dtype = parts[0].dtype

    @jax.custom_vjp
    def mix(a: Any) -> Any:
        return sum(a[i] * p.astype(jnp.float32) for i, p in enumerate(parts)).astype(dtype)

    def fwd(a: Any) -> tuple[Any, None]:
        return mix(a), None

    def bwd(_res: None, g: Any) -> tuple[Any]:
        g32 = g.astype(jnp.float32)
        return (jnp.stack([jnp.vdot(g32, p.astype(jnp.float32)) for p in parts]),)

    mix.defvjp(fwd, bwd)
    return mix


class JaxMergeProblem(MergeProblem):
    """`MergeProblem` over openpi candidates: numpy trees for the float64 mixes, jax.grad for gradient descent."""

    def __init__(self, ckpts: Sequence[OrbaxCheckpoint], evaluator: JaxHookEvaluator | None,
                 names: Sequence[str] | None = None) -> None:
        self.ckpts = list(ckpts)
        self.names = list(names) if names is not None else [ck.path.name for ck in ckpts]
        self.evaluator = evaluator
        self.norm_files = ckpts[0].norm_stats_files()
        self.states = [{"arrays": restore_params(ck), "norm_stats": self._read_stats(ck)} for ck in ckpts]
        self.accumulate = "float64"
        self._cand_losses: list[float] | None = None
        self._cache: dict[tuple[float, ...], float] = {}
        self._jax: list[dict[str, Any]] | None = None

    def _read_stats(self, ck: OrbaxCheckpoint) -> dict[str, Any]:
        return {str(Path(rel).parent.relative_to("assets")): read_norm_stats(ck.path / rel) for rel in self.norm_files}

    def mix_stats(self, alpha: Sequence[float]) -> NormStats:
        out: NormStats = {}
        for rel in self.norm_files:
            asset = str(Path(rel).parent.relative_to("assets"))
            out[asset] = mix_norm_stats([s["norm_stats"][asset] for s in self.states], alpha,
                                        [ck.path / rel for ck in self.ckpts])
        return out

    def mix(self, alpha: Sequence[float]) -> dict[str, Any]:
        """The float64 mix the merged params/ will hold, with its mixed norm stats."""
        a = [float(x) for x in alpha]
        arrays = {leaf.key: mix_or_copy([s["arrays"][leaf.key] for s in self.states], a, leaf.dtype,
                                        lambda k=leaf.key: f"params {k!r}") for leaf in self.ckpts[0].leaves}
        return {"arrays": arrays, "norm_stats": self.mix_stats(a)}

    def candidate_losses(self) -> list[float]:
        if self._cand_losses is None:
            ev = self._need_evaluator()
            one_hot = [{"arrays": s["arrays"], "norm_stats": self.mix_stats([float(j == i) for j in range(self.n)])}
                       for i, s in enumerate(self.states)]
            self._cand_losses = [ev.loss(s) for s in one_hot]
            for i, loss in enumerate(self._cand_losses):
                self._cache[tuple(float(j == i) for j in range(self.n))] = loss
        return list(self._cand_losses)

    def loss_and_alpha_grad(self, alpha: Sequence[float], batches: Sequence[int] | None = None
                            ) -> tuple[float, np.ndarray]:
        import jax.numpy as jnp  # optional extra chi0[jax]

        ev = self._need_evaluator()
        if self._jax is None:  # the candidates as jax arrays, converted once for every iteration
            self._jax = [{k: jnp.asarray(v) for k, v in s["arrays"].items()} for s in self.states]
        return ev.loss_and_alpha_grad(self._jax, alpha, self.mix_stats(alpha), batches)


def jax_hook_evaluator(spec: str | JaxLossFunction, ck: OrbaxCheckpoint, val_root: str | os.PathLike[str], *,
                       chunk_length: int | None, batch_size: int = 32, num_batches: int = 8,
                       seed: int = 0) -> JaxHookEvaluator:
    """The evaluator of `chi0 merge --loss` on openpi candidates: fixed batches of `val_root` cut to
    `chunk_length` (openpi's `action_horizon`), scored by the JAX loss function `spec`."""
    if chunk_length is None:
        raise ValueError(f"{ck.path}: an openpi step folder names no action horizon; pass --chunk-length "
                         "(your config's model.action_horizon, e.g. 50)")
    fn = load_loss_function(spec) if isinstance(spec, str) else spec
    ds = ChunkDataset(val_root, chunk_length=int(chunk_length))
    if len(ds) == 0:
        raise ValueError(f"{val_root}: validation dataset has no frames")
    batches = fixed_batches(ds, batch_size=batch_size, num_batches=num_batches, seed=seed)
    return JaxHookEvaluator(fn, batches, ck, seed=seed, name=spec if isinstance(spec, str) else "")


def build_orbax_problem(ckpts: Sequence[OrbaxCheckpoint], *, val: str | os.PathLike[str] | None = None,
                        evaluator: JaxHookEvaluator | None = None, loss: Any = None, batch_size: int = 32,
                        num_batches: int = 8, seed: int = 0, chunk_length: int | None = None) -> JaxMergeProblem:
    """A `JaxMergeProblem` over openpi candidates, its evaluator built from `val` and the JAX `loss` hook."""
    if evaluator is None and val is not None:
        if loss is None:
            raise ValueError(f"{ckpts[0].path}: chi0 has no loss of its own for openpi JAX checkpoints; name your "
                             "JAX loss with --loss MODULE:FUNCTION (docs/arithmetic.md), or use strategy average "
                             "or manual")
        evaluator = jax_hook_evaluator(loss, ckpts[0], val, chunk_length=chunk_length, batch_size=batch_size,
                                       num_batches=num_batches, seed=seed)
    names = [ck.path.name for ck in ckpts]
    if len(set(names)) < len(names):
        names = [str(ck.path) for ck in ckpts]
    return JaxMergeProblem(ckpts, evaluator, names)
