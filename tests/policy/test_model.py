"""FlowMatchingPolicy: flow-matching loss, sampling, indicator conditioning and CFG."""

from __future__ import annotations

import pytest
import torch

from chi0.keys import split_task
from chi0.policy import FlowMatchingPolicy
from chi0.policy.model import task_bucket
from chi0.policy.synthetic import SyntheticChunkDataset

from .policy_helpers import A, E, H, batch_of, small_config


def test_loss_is_scalar_with_gradients_everywhere_used():
    ds = SyntheticChunkDataset(8, chunk_length=H, env_dim=E, cameras=("observation.images.top",))
    model = FlowMatchingPolicy(small_config(cameras=["observation.images.top"], image_shape=[3, 24, 32]),
                               ds.stats())
    loss = model.compute_loss(batch_of(ds, 8))
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    cnn_grads = [p.grad for p in model.image_encoders.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in cnn_grads[:1])
    assert model.state_proj[0].weight.grad.abs().sum() > 0


def test_fixed_noise_and_time_make_the_loss_deterministic():
    ds = SyntheticChunkDataset(8, chunk_length=H, env_dim=E)
    model = FlowMatchingPolicy(small_config(), ds.stats()).eval()
    b = batch_of(ds, 8)
    noise, t = torch.randn(8, H, A), torch.rand(8)
    assert model.compute_loss(b, noise=noise, time=t) == model.compute_loss(b, noise=noise, time=t)
    assert model.compute_loss(b, noise=noise, time=t) != model.compute_loss(b, noise=noise, time=t * 0.5)


def test_padded_actions_do_not_contribute_to_the_loss():
    ds = SyntheticChunkDataset(4, chunk_length=H, env_dim=E, pad_last=3)
    model = FlowMatchingPolicy(small_config(), ds.stats()).eval()
    b = batch_of(ds, 4)
    noise, t = torch.randn(4, H, A), torch.rand(4)
    b["action_is_pad"][1] = True  # item 1 is all padding: nothing about it may reach the loss
    before = model.compute_loss(b, noise=noise, time=t)
    b["action"][1] += 100.0
    assert torch.allclose(model.compute_loss(b, noise=noise, time=t), before)
    b["action"][2] += 100.0  # item 2 is real data
    assert model.compute_loss(b, noise=noise, time=t) > before * 2


def test_flow_time_is_beta_shaped_within_the_noise_range():
    model = FlowMatchingPolicy(small_config())
    torch.manual_seed(0)
    t = model.sample_time(20_000)
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1) leans towards noise: mean 0.6 (scaled into [0.001, 1])
    assert abs(t.mean().item() - (0.6 * 0.999 + 0.001)) < 0.01


def test_delta_actions_round_trip_and_use_the_state():
    ds = SyntheticChunkDataset(4, chunk_length=H, env_dim=E)
    mask = [True] * 6 + [False] + [True] * 6 + [False]
    model = FlowMatchingPolicy(small_config(action_mode="delta", delta_mask=mask), ds.stats())
    b = batch_of(ds, 4)
    state = b["observation.state"]
    x = model.actions_to_model(b["action"], state)
    assert torch.allclose(model.actions_from_model(x, state), b["action"], atol=1e-5)
    shifted = model.actions_to_model(b["action"] + 1.0, state + 1.0)
    # joints are relative to the state (unchanged when both shift), grippers are absolute (change)
    assert torch.allclose(shifted[..., 0], x[..., 0], atol=1e-5)
    assert not torch.allclose(shifted[..., 6], x[..., 6], atol=1e-3)


def test_sampling_shapes_and_identical_noise_gives_identical_chunks(trained_adv, adv_data):
    b = batch_of(adv_data, 3)
    noise = torch.randn(3, H, A)
    a1 = trained_adv.sample(b, noise=noise, indicator="positive")
    a2 = trained_adv.sample(b, noise=noise, indicator="positive")
    assert a1.shape == (3, H, A) and torch.equal(a1, a2)
    assert not torch.equal(a1, trained_adv.sample(b, noise=torch.randn(3, H, A), indicator="positive"))


def test_indicator_conditioning_changes_predictions_towards_the_labelled_behaviour(trained_adv, adv_data):
    n = 32
    b = batch_of(adv_data, n)
    noise = torch.randn(n, H, A, generator=torch.Generator().manual_seed(3))
    pos = trained_adv.sample(b, noise=noise, indicator="positive")
    neg = trained_adv.sample(b, noise=noise, indicator="negative")
    assert (pos - neg).abs().mean() > 0.02
    # on items labelled positive the "positive" chunk is closer to the data than the "negative" one
    lab = b["advantage_indicator"].reshape(-1)
    err_pos = (pos[lab] - b["action"][lab]).abs().mean()
    err_neg = (neg[lab] - b["action"][lab]).abs().mean()
    assert err_pos < err_neg


def test_cfg_with_beta_one_equals_plain_positive_conditioning(trained_adv, adv_data):
    b = batch_of(adv_data, 4)
    noise = torch.randn(4, H, A)
    plain = trained_adv.sample(b, noise=noise, indicator="positive")
    cfg1 = trained_adv.sample(b, noise=noise, indicator="positive", cfg_scale=1.0)
    cfg3 = trained_adv.sample(b, noise=noise, indicator="positive", cfg_scale=3.0)
    torch.testing.assert_close(cfg1, plain, atol=1e-5, rtol=1e-5)
    assert (cfg3 - plain).abs().max() > 1e-3  # β > 1 extrapolates away from plain conditioning


def test_indicator_dropout_only_in_training_mode(adv_data):
    model = FlowMatchingPolicy(small_config(advantage_conditioned=True, indicator_dropout=1.0), adv_data.stats())
    b = batch_of(adv_data, 8)
    noise, t = torch.randn(8, H, A), torch.rand(8)
    model.eval()
    cond = model.compute_loss(b, noise=noise, time=t)
    model.train()
    dropped = model.compute_loss(b, noise=noise, time=t)  # every indicator -> "none"
    b_none = {k: v for k, v in b.items() if k != "advantage_indicator"}
    model.eval()
    assert torch.allclose(dropped, model.compute_loss(b_none, noise=noise, time=t))
    assert not torch.allclose(dropped, cond)


def test_task_suffix_is_parsed_as_indicator_and_hashes_stably():
    assert split_task("fold the shirt, Advantage: positive") == ("fold the shirt", "positive")
    assert split_task("fold the shirt") == ("fold the shirt", None)
    assert task_bucket("fold the shirt, Advantage: negative", 32) == task_bucket("fold the shirt", 32)
    model = FlowMatchingPolicy(small_config(advantage_conditioned=True))
    b = {"observation.state": torch.zeros(2, 14), "task": ["x, Advantage: positive", "x, Advantage: negative"]}
    assert model.indicator_ids(b, 2).tolist() == [1, 2]


def test_bad_batches_name_the_key():
    model = FlowMatchingPolicy(small_config())
    with pytest.raises(KeyError, match="observation.environment_state"):
        model.sample({"observation.state": torch.zeros(1, 14), "task": ["t"]})
    with pytest.raises(ValueError, match=r"observation.state.*\[B, 14\]"):
        model.sample({"observation.state": torch.zeros(1, 9), "task": ["t"]})
