"""Validation loss of a set of weights, comparable across candidates and mixes.

Every α strategy needs the same thing: "what is the validation loss of these weights?"
(and, for gradient descent, its gradient with respect to the weights). `LossEvaluator` is
that small interface. `TorchLossEvaluator` implements it for any `nn.Module` with
`compute_loss(batch, *, noise=None, time=None)`: the batches are drawn once, and the flow
noise and flow time for each batch are drawn once with a fixed seed, so every candidate and
every mix is scored on exactly the same problem (as the reference does with one fixed key).

A state is a flat `{name: tensor}`: the model's state dict, plus normalisation statistics
under `STATS_PREFIX` (e.g. `"@stats/action/mean"`), which the evaluator hands to the model's
`load_stats` — so mixing statistics with α changes the loss just as it will at deployment.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

from chi0.keys import ACTION_KEY

STATS_PREFIX = "@stats/"

State = Mapping[str, torch.Tensor]


@runtime_checkable
class LossEvaluator(Protocol):
    """Loss (and its gradient w.r.t. the floating-point weights) of a state on fixed batches."""

    @property
    def num_batches(self) -> int: ...

    def loss(self, state: State, batches: Sequence[int] | None = None) -> float:
        """Mean loss over `batches` (indices into the fixed batches; None = all)."""
        ...

    def loss_and_grad(self, state: State, batches: Sequence[int] | None = None
                      ) -> tuple[float, dict[str, torch.Tensor]]:
        """Mean loss and `{name: ∂L/∂θ[name]}` for the trainable tensors of `state`."""
        ...


def split_stats(state: State) -> tuple[dict[str, torch.Tensor], dict[str, dict[str, torch.Tensor]]]:
    """`(weights, {feature: {stat: tensor}})` from a flat state with `@stats/<feature>/<stat>` keys."""
    weights: dict[str, torch.Tensor] = {}
    stats: dict[str, dict[str, torch.Tensor]] = {}
    for key, t in state.items():
        if key.startswith(STATS_PREFIX):
            feat, stat = key[len(STATS_PREFIX):].rsplit("/", 1)
            stats.setdefault(feat, {})[stat] = t
        else:
            weights[key] = t
    return weights, stats


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def batch_indices(num_batches: int, batches: Sequence[int] | None) -> list[int]:
    """Which fixed validation batches a loss call uses: all of them, or the given ones (wrapping around)."""
    idx = list(range(num_batches)) if batches is None else [int(i) % num_batches for i in batches]
    if not idx:
        raise ValueError("validation: empty batch selection")
    return idx


class FixedBatches:
    """An evaluator's fixed validation batches, which a loss call picks by index (torch and JAX alike)."""

    batches: list[Any]

    @property
    def num_batches(self) -> int:
        return len(self.batches)

    def _indices(self, batches: Sequence[int] | None) -> list[int]:
        return batch_indices(self.num_batches, batches)


def fixed_noise_and_time(model: nn.Module, batch: Mapping[str, Any], seed: int
                         ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """One draw of flow noise (shaped like `batch["action"]`) and flow time `[B]` for a batch.

    The model's own `sample_time(batch_size)` is used when it has one (so the time
    distribution is the one it trained with), run under a forked, seeded RNG.
    """
    action = batch.get(ACTION_KEY)
    if not isinstance(action, torch.Tensor):
        return None, None
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(action.shape, generator=gen, dtype=torch.float32)
    b = action.shape[0]
    sample_time = getattr(model, "sample_time", None)
    if callable(sample_time):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + 1)
            time = sample_time(b).detach().to("cpu", torch.float32)
    else:
        time = torch.rand(b, generator=gen) * 0.999 + 0.001
    return noise, time


class TorchLossEvaluator(FixedBatches):
    """`LossEvaluator` for a torch model with `compute_loss(batch, *, noise=None, time=None)`.

    The model is put in eval mode (no dropout) and reused: each call copies the state into it.
    `batches` are fixed; noise/time per batch are drawn once from `seed + batch index`.
    """

    def __init__(self, model: nn.Module, batches: Iterable[Mapping[str, Any]], *, seed: int = 0,
                 load_stats: Callable[[nn.Module, dict[str, dict[str, torch.Tensor]]], None] | None = None
                 ) -> None:
        self.model = model.eval()
        self.device = next(iter(model.parameters())).device
        self.batches = [_to_device(b, self.device) for b in batches]
        if not self.batches:
            raise ValueError("validation: need at least one batch")
        self.noise_time = []
        for i, b in enumerate(self.batches):
            noise, time = fixed_noise_and_time(model, b, seed + 1000 * i)
            self.noise_time.append((None if noise is None else noise.to(self.device),
                                    None if time is None else time.to(self.device)))
        self._load_stats = load_stats
        self.calls = 0

    def _load(self, state: State) -> None:
        weights, stats = split_stats(state)
        self.model.load_state_dict(weights, strict=True)
        if stats:
            if self._load_stats is None:
                loader = getattr(self.model, "load_stats", None)
                if not callable(loader):
                    raise ValueError("validation: the state holds statistics but the model has no load_stats()")
                loader(stats)
            else:
                self._load_stats(self.model, stats)

    def _mean_loss(self, idx: Sequence[int]) -> torch.Tensor:
        total = None
        for i in idx:
            noise, time = self.noise_time[i]
            loss = self.model.compute_loss(self.batches[i], noise=noise, time=time)
            total = loss if total is None else total + loss
        assert total is not None
        return total / len(idx)

    def loss(self, state: State, batches: Sequence[int] | None = None) -> float:
        self.calls += 1
        idx = self._indices(batches)
        self._load(state)
        with torch.no_grad():
            return float(self._mean_loss(idx))

    def loss_and_grad(self, state: State, batches: Sequence[int] | None = None
                      ) -> tuple[float, dict[str, torch.Tensor]]:
        self.calls += 1
        idx = self._indices(batches)
        self._load(state)
        self.model.zero_grad(set_to_none=True)
        with torch.enable_grad():
            loss = self._mean_loss(idx)
            loss.backward()
        grads = {name: p.grad.detach().to("cpu").clone() for name, p in self.model.named_parameters()
                 if p.grad is not None}
        self.model.zero_grad(set_to_none=True)
        return float(loss.detach()), grads


def fixed_batches(dataset: torch.utils.data.Dataset, *, batch_size: int = 32, num_batches: int = 8,
                  seed: int = 0) -> list[dict[str, Any]]:
    """The first `num_batches` batches of a loader shuffled with `seed` (the reference uses a loader's
    first batches), collated once and kept, so every candidate sees the same examples."""
    gen = torch.Generator().manual_seed(seed)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, generator=gen,
                                         num_workers=0, drop_last=False)
    out = []
    for batch in loader:
        out.append(batch)
        if len(out) >= num_batches:
            break
    if not out:
        raise ValueError("validation dataset is empty")
    return out
