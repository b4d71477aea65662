"""Real-time chunking: the soft prefix mask, the guidance weight, guided and training-time inpainting."""

from __future__ import annotations

import math

import pytest
import torch

from chi0.policy import guidance_weight, prefix_weights

from .policy_helpers import A, H, batch_of


@pytest.mark.parametrize("schedule", ["exp", "linear", "ones", "zeros"])
def test_prefix_mask_is_one_on_the_delay_zero_after_the_prefix(schedule):
    w = prefix_weights(20, 12, 4, schedule)
    assert w.shape == (20,)
    assert torch.all(w[:4] == 1.0) and torch.all(w[12:] == 0.0)
    soft = w[4:12]
    assert torch.all(soft >= 0) and torch.all(soft <= 1)
    assert torch.all(soft[1:] <= soft[:-1])  # non-increasing over the overlap
    if schedule == "ones":
        assert torch.all(soft == 1)
    if schedule == "zeros":
        assert torch.all(soft == 0)


def test_exp_schedule_matches_the_paper_formula():
    h, p, d = 10, 8, 2
    w = prefix_weights(h, p, d, "exp")
    for i in range(d, p):
        c = (p - i) / (p - d + 1)
        assert w[i].item() == pytest.approx(c * (math.exp(c) - 1) / (math.e - 1), rel=1e-5)
    lin = prefix_weights(h, p, d, "linear")
    assert lin[d].item() == pytest.approx((p - d) / (p - d + 1))


def test_prefix_longer_than_the_chunk_and_delay_beyond_the_prefix_are_clamped():
    assert torch.all(prefix_weights(5, 50, 2, "ones") == 1)
    assert torch.all(prefix_weights(8, 3, 10, "exp")[:3] == 1) and torch.all(prefix_weights(8, 3, 10)[3:] == 0)
    with pytest.raises(ValueError, match="schedule"):
        prefix_weights(8, 3, 1, "cosine")


def test_guidance_weight_is_clipped_and_follows_the_formula():
    assert guidance_weight(1.0, 5.0) == 5.0  # pure noise: infinite -> clipped
    assert guidance_weight(0.0, 5.0) == 5.0
    tau = 0.5  # (1-τ)/(τ r²) with r² = 0.5 -> 2
    assert guidance_weight(1 - tau, 100.0) == pytest.approx(2.0)
    assert guidance_weight(1 - tau, 1.5) == 1.5


def _far_prefix(model, b, noise):
    base = model.sample(b, noise=noise, indicator="positive")
    offset = torch.where(torch.arange(A) % 2 == 0, 1.0, -1.0) * b["action"].std()
    return base, base + offset


def test_rtc_guidance_keeps_the_frozen_prefix_and_unguided_sampling_does_not(trained_adv, adv_data):
    b = batch_of(adv_data, 4)
    noise = torch.randn(4, H, A, generator=torch.Generator().manual_seed(0))
    base, prefix = _far_prefix(trained_adv, b, noise)
    d = 5
    plain = trained_adv.sample(b, noise=noise, indicator="positive", prefix=prefix[:, :12], delay=d, rtc="none")
    guided = trained_adv.sample(b, noise=noise, indicator="positive", prefix=prefix[:, :12], delay=d,
                                rtc="guidance", max_guidance=20.0)
    err_plain = (plain[:, :d] - prefix[:, :d]).abs().mean()
    err_guided = (guided[:, :d] - prefix[:, :d]).abs().mean()
    assert torch.equal(plain, base)  # rtc="none" ignores the prefix
    assert err_guided < 0.15 * err_plain
    # beyond the prefix (mask 0) the chunk is free: it stays nearer the unguided chunk than the prefix offset
    assert (guided[:, 12:] - base[:, 12:]).abs().mean() < (prefix[:, 12:] - base[:, 12:]).abs().mean()


def test_weaker_guidance_adheres_less(trained_adv, adv_data):
    b = batch_of(adv_data, 4)
    noise = torch.randn(4, H, A, generator=torch.Generator().manual_seed(1))
    _, prefix = _far_prefix(trained_adv, b, noise)
    errs = []
    for beta in (0.5, 20.0):
        out = trained_adv.sample(b, noise=noise, indicator="positive", prefix=prefix[:, :10], delay=4,
                                 rtc="guidance", max_guidance=beta)
        errs.append((out[:, :4] - prefix[:, :4]).abs().mean())
    assert errs[1] < errs[0]


def test_training_time_rtc_reproduces_the_prefix_exactly(trained_adv, adv_data):
    b = batch_of(adv_data, 4)
    noise = torch.randn(4, H, A, generator=torch.Generator().manual_seed(2))
    _, prefix = _far_prefix(trained_adv, b, noise)
    d = 3
    out = trained_adv.sample(b, noise=noise, indicator="positive", prefix=prefix[:, :10], delay=d, rtc="training")
    assert torch.equal(out[:, :d], prefix[:, :d])
    assert not torch.equal(out[:, d:], prefix[:, d:])
    # "auto" picks training-time RTC for a model trained with it when the delay fits
    auto = trained_adv.sample(b, noise=noise, indicator="positive", prefix=prefix[:, :10], delay=d)
    assert torch.equal(auto, out)


def test_prefix_shape_errors_name_the_expected_shape(trained_adv, adv_data):
    b = batch_of(adv_data, 2)
    with pytest.raises(ValueError, match="prefix"):
        trained_adv.sample(b, prefix=torch.zeros(5, A + 1), delay=1)
