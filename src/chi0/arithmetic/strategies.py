"""Choosing α: every strategy of the paper (and a few from the merging literature) by name.

A `MergeProblem` holds the candidates' states in memory and a `LossEvaluator`; strategies
only ask it for losses of mixes (cached) and, for gradient descent, for ∂L/∂α. Each
strategy returns a `StrategyResult` with α, the merged validation loss on all batches and
a trace of what it tried, which goes into `merge_report.json`.

Reference choices (NOTES.md, "Model Arithmetic"): inverse loss αᵢ ∝ (1/(Lᵢ+1e-8))²;
gradient descent on α = softmax(w), w = 0 at start, Adam (lr 0.05) with cosine decay to
0.01×, 50 iterations, one validation batch per iteration, gradient gₖ = ⟨∂L/∂θ, θₖ⟩ then
the softmax Jacobian αⱼ(gⱼ − Σ αₖgₖ), returning the mix with the lowest batch loss seen;
the adaptive variant scales the gradient by (loss/0.05)²; greedy forward selection from
the best single candidate with uniform weights over the chosen set.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from chi0.arithmetic.evaluator import STATS_PREFIX, LossEvaluator, State
from chi0.arithmetic.merge import mix_tensors, normalize_weights
from chi0.arithmetic.stats_mix import mix_flat_stats

STRATEGIES = ("average", "inverse_loss", "gradient_descent", "adaptive_gradient_descent", "greedy",
              "greedy_soup", "manual")
NEEDS_LOSS = frozenset({"inverse_loss", "gradient_descent", "adaptive_gradient_descent", "greedy",
                        "greedy_soup"})


def mix_states(states: Sequence[State], alpha: Sequence[float], accumulate: torch.dtype = torch.float64
               ) -> dict[str, torch.Tensor]:
    """Σ αᵢ stateᵢ per floating tensor (own dtype out), integers from the first; statistics
    (`@stats/...` keys) as the α-mixture's statistics.

    The same arithmetic as the streaming merge (with the same `accumulate` dtype), so the loss of
    a mix is the loss of the file.
    """
    a = [float(x) for x in alpha]
    out: dict[str, torch.Tensor] = {}
    stat_keys = [k for k in states[0] if k.startswith(STATS_PREFIX)]
    stats = mix_flat_stats([{k: s[k] for k in stat_keys} for s in states], a) if stat_keys else {}
    for key, t in states[0].items():
        if key in stats:
            out[key] = stats[key]
        elif t.is_floating_point():
            out[key] = mix_tensors([s[key] for s in states], a, t.dtype, accumulate)
        else:
            out[key] = t
    return out


class MergeProblem:
    """Candidates in memory + an evaluator; losses of candidates and mixes are cached."""

    def __init__(self, states: Sequence[State], evaluator: LossEvaluator | None,
                 names: Sequence[str] | None = None, accumulate: torch.dtype = torch.float64) -> None:
        if not states:
            raise ValueError("merge: need at least one candidate")
        self.states = [dict(s) for s in states]
        self.names = list(names) if names is not None else [f"candidate_{i}" for i in range(len(states))]
        ref = self.states[0]
        for name, s in zip(self.names[1:], self.states[1:]):
            if set(s) != set(ref):
                k = sorted(set(s) ^ set(ref))[0]
                raise ValueError(f"merge: tensor {k!r} is in one of {self.names[0]}, {name} but not the other")
            for k, t in ref.items():
                if s[k].shape != t.shape or s[k].dtype != t.dtype:
                    raise ValueError(f"merge: tensor {k!r} is {t.dtype}{list(t.shape)} in {self.names[0]} but "
                                     f"{s[k].dtype}{list(s[k].shape)} in {name}")
                if not t.is_floating_point() and not k.startswith(STATS_PREFIX) and not torch.equal(t, s[k]):
                    raise ValueError(f"merge: {t.dtype} tensor {k!r} differs between {self.names[0]} and {name}")
        self.evaluator = evaluator
        self.accumulate = accumulate  # the final merge's accumulation dtype, so losses are of that merge
        self._cand_losses: list[float] | None = None
        self._cache: dict[tuple[float, ...], float] = {}

    @property
    def n(self) -> int:
        return len(self.states)

    def _need_evaluator(self) -> LossEvaluator:
        if self.evaluator is None:
            raise ValueError("this strategy needs validation data (an evaluator), none was given")
        return self.evaluator

    def mix(self, alpha: Sequence[float]) -> dict[str, torch.Tensor]:
        return mix_states(self.states, alpha, self.accumulate)

    def candidate_losses(self) -> list[float]:
        """Validation loss of each candidate on all batches (computed once)."""
        if self._cand_losses is None:
            ev = self._need_evaluator()
            self._cand_losses = [ev.loss(s) for s in self.states]
            for i, loss in enumerate(self._cand_losses):
                self._cache[tuple(float(j == i) for j in range(self.n))] = loss
        return list(self._cand_losses)

    def loss(self, alpha: Sequence[float]) -> float:
        """Validation loss of the mix α on all batches (cached per α)."""
        key = tuple(float(a) for a in normalize_weights(alpha, self.n))
        if key not in self._cache:
            self._cache[key] = self._need_evaluator().loss(self.mix(key))
        return self._cache[key]

    def loss_and_alpha_grad(self, alpha: Sequence[float], batches: Sequence[int] | None = None
                            ) -> tuple[float, np.ndarray]:
        """Loss of the mix and ∂L/∂αₖ = Σ_tensors ⟨∂L/∂θ, θₖ⟩ — one backward pass of the merged model."""
        loss, grads = self._need_evaluator().loss_and_grad(self.mix(alpha), batches)
        g = np.zeros(self.n, dtype=np.float64)
        for name, grad in grads.items():
            gd = grad.to(torch.float64).reshape(-1)
            for k, s in enumerate(self.states):
                g[k] += float(torch.dot(gd, s[name].to(torch.float64).reshape(-1)))
        return loss, g


@dataclass
class StrategyResult:
    """What a strategy chose and how: goes into merge_report.json."""

    strategy: str
    alpha: list[float]
    merged_loss: float | None
    trace: list[dict[str, Any]] = field(default_factory=list)
    selected: list[int] | None = None
    params: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _result(problem: MergeProblem, name: str, alpha: np.ndarray, trace=None, selected=None, params=None,
            evaluate: bool = True) -> StrategyResult:
    alpha = normalize_weights(alpha, problem.n)
    loss = problem.loss(alpha) if (evaluate and problem.evaluator is not None) else None
    return StrategyResult(name, alpha.tolist(), loss, trace or [], selected, params or {})


def average(problem: MergeProblem) -> StrategyResult:
    """αᵢ = 1/n."""
    return _result(problem, "average", np.full(problem.n, 1.0 / problem.n))


def manual(problem: MergeProblem, weights: Sequence[float]) -> StrategyResult:
    """User-given weights (validated, normalised)."""
    return _result(problem, "manual", normalize_weights(weights, problem.n), params={"weights": list(weights)})


def inverse_loss_weights(losses: Sequence[float], p: float = 2.0, eps: float = 1e-8) -> np.ndarray:
    """αᵢ ∝ (1/(Lᵢ+ε))^p, normalised."""
    w = (1.0 / (np.asarray(losses, dtype=np.float64) + eps)) ** p
    return normalize_weights(w, len(w))


def inverse_loss(problem: MergeProblem, p: float = 2.0, eps: float = 1e-8) -> StrategyResult:
    losses = problem.candidate_losses()
    return _result(problem, "inverse_loss", inverse_loss_weights(losses, p, eps), params={"p": p, "eps": eps})


def softmax(w: np.ndarray) -> np.ndarray:
    e = np.exp(w - np.max(w))
    return e / e.sum()


def cosine_lr(step: int, total: int, lr: float, final_factor: float) -> float:
    """optax.cosine_decay_schedule(lr, total, alpha=final_factor) at `step`."""
    frac = min(step, total) / max(total, 1)
    return lr * ((1 - final_factor) * 0.5 * (1 + math.cos(math.pi * frac)) + final_factor)


def gradient_descent(problem: MergeProblem, *, iterations: int = 50, lr: float = 0.05,
                     final_lr_factor: float = 0.01, adaptive: bool = False, target_loss: float = 0.05,
                     betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> StrategyResult:
    """Adam on w with α = softmax(w); one validation batch per iteration; best mix seen wins."""
    ev = problem._need_evaluator()
    n = problem.n
    w = np.zeros(n)
    m = np.zeros(n)
    v = np.zeros(n)
    best_loss, best_alpha = math.inf, softmax(w)
    trace = []
    for t in range(iterations):
        alpha = softmax(w)
        batch = t % ev.num_batches
        loss, g_alpha = problem.loss_and_alpha_grad(alpha, [batch])
        if loss < best_loss:
            best_loss, best_alpha = loss, alpha.copy()
        g_w = alpha * (g_alpha - float(alpha @ g_alpha))
        if adaptive:
            g_w = g_w * (loss / target_loss) ** 2
        step_lr = cosine_lr(t, iterations, lr, final_lr_factor)
        m = betas[0] * m + (1 - betas[0]) * g_w
        v = betas[1] * v + (1 - betas[1]) * g_w ** 2
        m_hat = m / (1 - betas[0] ** (t + 1))
        v_hat = v / (1 - betas[1] ** (t + 1))
        w = w - step_lr * m_hat / (np.sqrt(v_hat) + eps)
        trace.append({"iteration": t, "batch": batch, "batch_loss": loss, "lr": step_lr,
                      "alpha": alpha.tolist(), "grad_w": g_w.tolist()})
    name = "adaptive_gradient_descent" if adaptive else "gradient_descent"
    params = {"iterations": iterations, "lr": lr, "final_lr_factor": final_lr_factor, "optimizer": "adam",
              "best_batch_loss": best_loss}
    if adaptive:
        params["target_loss"] = target_loss
    return _result(problem, name, best_alpha, trace=trace, params=params)


def _uniform(n: int, chosen: Sequence[int]) -> np.ndarray:
    a = np.zeros(n)
    a[list(chosen)] = 1.0 / len(chosen)
    return a


def greedy(problem: MergeProblem) -> StrategyResult:
    """Forward selection: from the best single candidate, add the one whose uniform average with the
    chosen set lowers the loss most; stop when none does."""
    losses = problem.candidate_losses()
    chosen = [int(np.argmin(losses))]
    current = losses[chosen[0]]
    trace: list[dict[str, Any]] = [{"step": 0, "chosen": list(chosen), "loss": current}]
    while len(chosen) < problem.n:
        tries = {i: problem.loss(_uniform(problem.n, [*chosen, i])) for i in range(problem.n) if i not in chosen}
        best = min(tries, key=tries.get)
        trace.append({"step": len(chosen), "tried": {str(i): v for i, v in tries.items()}, "best": best,
                      "loss": tries[best], "accepted": tries[best] < current})
        if not tries[best] < current:
            break
        chosen.append(best)
        current = tries[best]
    return _result(problem, "greedy", _uniform(problem.n, chosen), trace=trace, selected=sorted(chosen))


def greedy_soup(problem: MergeProblem) -> StrategyResult:
    """Wortsman et al. 2022: candidates sorted by loss; one pass; keep each that does not hurt."""
    losses = problem.candidate_losses()
    order = [int(i) for i in np.argsort(losses, kind="stable")]
    chosen = [order[0]]
    current = losses[order[0]]
    trace: list[dict[str, Any]] = [{"candidate": order[0], "loss": current, "accepted": True}]
    for i in order[1:]:
        loss = problem.loss(_uniform(problem.n, [*chosen, i]))
        keep = loss <= current
        trace.append({"candidate": i, "loss": loss, "accepted": keep})
        if keep:
            chosen.append(i)
            current = loss
    return _result(problem, "greedy_soup", _uniform(problem.n, chosen), trace=trace, selected=sorted(chosen))


def choose_alpha(problem: MergeProblem, strategy: str, *, weights: Sequence[float] | None = None,
                 options: Mapping[str, Any] | None = None) -> StrategyResult:
    """Run the strategy called `strategy` (see STRATEGIES); `options` go to it as keyword arguments."""
    opts = dict(options or {})
    table: dict[str, Callable[..., StrategyResult]] = {
        "average": average,
        "inverse_loss": inverse_loss,
        "gradient_descent": gradient_descent,
        "adaptive_gradient_descent": lambda p, **kw: gradient_descent(p, adaptive=True, **kw),
        "greedy": greedy,
        "greedy_soup": greedy_soup,
    }
    if strategy == "manual":
        if weights is None:
            raise ValueError("strategy 'manual' needs weights (one per candidate)")
        return manual(problem, weights)
    if strategy not in table:
        raise ValueError(f"strategy: expected one of {STRATEGIES}, got {strategy!r}")
    if strategy in NEEDS_LOSS and problem.evaluator is None:
        raise ValueError(f"strategy {strategy!r} needs validation data (--val)")
    return table[strategy](problem, **opts)
