"""α strategies and the validation evaluator, on real torch models whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from chi0.arithmetic.evaluator import TorchLossEvaluator
from chi0.arithmetic.strategies import (
    MergeProblem,
    choose_alpha,
    cosine_lr,
    inverse_loss_weights,
    softmax,
)


class Scalar(nn.Module):
    """Loss = θ² · mean(x²): the loss of a mix is known in closed form."""

    def __init__(self) -> None:
        super().__init__()
        self.theta = nn.Parameter(torch.zeros(1, dtype=torch.float64))

    def compute_loss(self, batch, *, noise=None, time=None):
        return ((batch["x"] * self.theta) ** 2).mean()


class TinyFlow(nn.Module):
    """A flow-matching chunk model: the loss depends on the noise and time it is given."""

    def __init__(self, seed: int, s: int = 3, a: int = 2) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.net = nn.Sequential(nn.Linear(s + a + 1, 16), nn.Tanh(), nn.Linear(16, a))
        self.register_buffer("counter", torch.tensor(3))

    def compute_loss(self, batch, *, noise=None, time=None):
        act, state = batch["action"], batch["observation.state"]
        b, h, _ = act.shape
        noise = torch.randn_like(act) if noise is None else noise.to(act)
        time = torch.rand(b, dtype=act.dtype) if time is None else time.to(act)
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * act
        inp = torch.cat([state[:, None].expand(b, h, state.shape[-1]), x_t, t.expand(b, h, 1)], -1)
        return ((self.net(inp) - (noise - act)) ** 2).mean()


def flow_batches(n: int = 3, dtype=torch.float64):
    g = torch.Generator().manual_seed(7)
    return [{"action": torch.randn(4, 5, 2, generator=g, dtype=dtype),
             "observation.state": torch.randn(4, 3, generator=g, dtype=dtype), "task": ["t"] * 4}
            for _ in range(n)]


def scalar_problem(values):
    model = Scalar()
    batches = [{"x": torch.tensor([1.0, -1.0], dtype=torch.float64)}]
    states = [{"theta": torch.tensor([v], dtype=torch.float64)} for v in values]
    return MergeProblem(states, TorchLossEvaluator(model, batches))


def test_greedy_and_greedy_soup_pick_the_known_sets():
    # losses 1, 1.44, 2.25. Greedy: A, then C (avg -0.25), then B (avg 0.233 < 0.25): all three.
    # Soup (one pass in loss order): B hurts A (1.1² > 1) and is skipped; C helps: {A, C}.
    problem = scalar_problem([1.0, 1.2, -1.5])
    g = choose_alpha(problem, "greedy")
    assert g.selected == [0, 1, 2]
    np.testing.assert_allclose(g.alpha, [1 / 3] * 3)
    np.testing.assert_allclose(g.merged_loss, (0.7 / 3) ** 2, rtol=1e-12)
    s = choose_alpha(problem, "greedy_soup")
    assert s.selected == [0, 2]
    np.testing.assert_allclose(s.alpha, [0.5, 0, 0.5])
    np.testing.assert_allclose(s.merged_loss, 0.0625, rtol=1e-12)
    assert [t["accepted"] for t in s.trace] == [True, False, True]


def test_greedy_stops_at_best_single_when_nothing_helps():
    problem = scalar_problem([0.1, 2.0, 3.0])
    g = choose_alpha(problem, "greedy")
    assert g.selected == [0] and g.alpha == [1.0, 0.0, 0.0]


def test_inverse_loss_matches_formula():
    problem = scalar_problem([1.0, 1.2, -1.5])
    res = choose_alpha(problem, "inverse_loss")
    losses = np.array([1.0, 1.44, 2.25])
    np.testing.assert_allclose(problem.candidate_losses(), losses, rtol=1e-12)
    expect = (1 / (losses + 1e-8)) ** 2
    np.testing.assert_allclose(res.alpha, expect / expect.sum(), rtol=1e-12)
    np.testing.assert_allclose(inverse_loss_weights([1.0, 3.0], p=1, eps=0.0), [0.75, 0.25])


def test_manual_and_bad_manual_weights():
    problem = scalar_problem([1.0, -3.0])
    assert choose_alpha(problem, "manual", weights=[3, 1]).alpha == [0.75, 0.25]
    for bad in ([1, -1], [float("nan"), 1], [0, 0]):
        with pytest.raises(ValueError, match="weights"):
            choose_alpha(problem, "manual", weights=bad)
    with pytest.raises(ValueError, match="strategy"):
        choose_alpha(problem, "nope")


def test_alpha_gradient_matches_finite_differences():
    models = [TinyFlow(seed).double() for seed in range(3)]
    states = [m.state_dict() for m in models]
    ev = TorchLossEvaluator(TinyFlow(0).double(), flow_batches(), seed=3)
    problem = MergeProblem(states, ev)
    w = np.array([0.3, -0.2, 0.1])
    alpha = softmax(w)
    _, g_alpha = problem.loss_and_alpha_grad(alpha, [1])
    g_w = alpha * (g_alpha - alpha @ g_alpha)
    h = 1e-5
    fd = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        plus = ev.loss(problem.mix(softmax(w + e)), [1])
        minus = ev.loss(problem.mix(softmax(w - e)), [1])
        fd.append((plus - minus) / (2 * h))
    np.testing.assert_allclose(g_w, fd, rtol=1e-5, atol=1e-9)
    assert np.abs(g_w).max() > 1e-4  # a real, non-trivial gradient


def test_gradient_descent_finds_the_optimum_mix():
    problem = scalar_problem([1.0, -3.0])  # optimum α = (0.75, 0.25), loss 0; average has loss 1
    res = choose_alpha(problem, "gradient_descent")
    assert len(res.trace) == 50
    assert res.merged_loss < 0.1 * problem.loss([0.5, 0.5])
    assert res.alpha[0] > 0.7
    assert res.params["best_batch_loss"] == min(t["batch_loss"] for t in res.trace)
    lrs = [t["lr"] for t in res.trace]
    assert lrs[0] == pytest.approx(0.05) and lrs == sorted(lrs, reverse=True)
    assert cosine_lr(50, 50, 0.05, 0.01) == pytest.approx(0.0005)
    ada = choose_alpha(problem, "adaptive_gradient_descent")
    assert ada.merged_loss < problem.loss([0.5, 0.5]) and ada.params["target_loss"] == 0.05


def test_gradient_descent_never_worse_than_average_on_one_batch():
    states = [TinyFlow(seed).double().state_dict() for seed in range(3)]
    problem = MergeProblem(states, TorchLossEvaluator(TinyFlow(0).double(), flow_batches(1)))
    res = choose_alpha(problem, "gradient_descent", options={"iterations": 10})
    assert res.merged_loss <= problem.loss([1, 1, 1])


def test_evaluator_uses_fixed_noise_and_time_and_caches_candidates():
    states = [TinyFlow(seed).state_dict() for seed in range(2)]
    ev = TorchLossEvaluator(TinyFlow(0), flow_batches(dtype=torch.float32), seed=11)
    a, b = ev.loss(states[0]), ev.loss(states[0])
    assert a == b  # same noise/time every call
    again = TorchLossEvaluator(TinyFlow(5), flow_batches(dtype=torch.float32), seed=11).loss(states[0])
    assert again == a  # reproducible across evaluators
    other = TorchLossEvaluator(TinyFlow(0), flow_batches(dtype=torch.float32), seed=12).loss(states[0])
    assert other != a  # the noise really enters the loss
    problem = MergeProblem(states, ev)
    calls = ev.calls
    losses = problem.candidate_losses()
    problem.candidate_losses()
    problem.loss([1, 0])
    assert ev.calls == calls + 2  # once per candidate, then cached
    assert losses[0] == a


def test_integer_buffers_must_agree():
    s0, s1 = TinyFlow(0).state_dict(), TinyFlow(1).state_dict()
    s1["counter"] = torch.tensor(4)
    with pytest.raises(ValueError, match="counter"):
        MergeProblem([s0, s1], None)
