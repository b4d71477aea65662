"""The action experts: presets, the input skip, old checkpoints loading as the architecture they were."""

from __future__ import annotations

import pytest
import torch

from chi0.policy import FlowMatchingPolicy, PolicyConfig, load_checkpoint, save_checkpoint, unit_stats
from chi0.policy.config import LEGACY_ARCHITECTURE
from chi0.policy.folder import CONFIG_FILE
from chi0.policy.model import ROW_BLOCK
from chi0.train.presets import PRESETS, policy_preset
from chi0.utils import read_json, write_json

H, A = 10, 14


def _model(**kw) -> FlowMatchingPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(state_dim=A, action_dim=A, chunk_length=H, dim=32, depth=1, **kw)
    return FlowMatchingPolicy(cfg, unit_stats(A))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_trains_and_samples_the_chunk_shape(preset):
    cfg = policy_preset(preset, PolicyConfig(state_dim=A, action_dim=A, chunk_length=H, dim=32, depth=1))
    model = FlowMatchingPolicy(cfg, unit_stats(A))
    batch = {"observation.state": torch.randn(3, A), "action": torch.randn(3, H, A), "task": "t"}
    model.compute_loss(batch).backward()
    assert model.eval().sample(batch, num_steps=2).shape == (3, H, A)


@pytest.mark.parametrize("preset", ["default", "mlp"])
def test_a_sampled_row_is_the_same_at_any_batch_size(preset):
    """Batched trials must equal one-at-a-time trials bit for bit; a small model (2 heads, 2 tokens) once showed
    rounding-level differences from batched attention products."""
    cfg = policy_preset(preset, PolicyConfig(state_dim=A, action_dim=A, chunk_length=H, dim=32, depth=1, heads=2,
                                             num_steps=2))
    torch.manual_seed(0)
    model = FlowMatchingPolicy(cfg, unit_stats(A)).eval()
    n = ROW_BLOCK + 6  # the products cross blocks of ROW_BLOCK rows (the MLP's rows are items, the transformer's tokens)
    state, noise = torch.randn(n, A), torch.randn(n, H, A)
    whole = model.sample({"observation.state": state, "task": "t"}, noise=noise)
    for size in (1, 7):
        parts = [model.sample({"observation.state": state[i:i + size], "task": "t"}, noise=noise[i:i + size])
                 for i in range(0, n, size)]
        assert torch.equal(torch.cat(parts), whole)


def test_auto_patch_is_the_largest_divisor_up_to_five():
    assert [PolicyConfig(chunk_length=h).patch for h in (50, 16, 12, 7, 10)] == [5, 4, 4, 1, 5]
    with pytest.raises(ValueError, match="action_patch"):
        PolicyConfig(chunk_length=50, action_patch=3)


def test_the_input_skip_carries_the_noise_past_a_narrow_expert():
    """With the expert's own output zeroed, the velocity is g * x_t: the skip alone can reproduce its input."""
    model = _model(expert="mlp", mlp_width=16)
    with torch.no_grad():
        model.mlp_expert.out.weight.zero_()
        model.mlp_expert.out.bias.zero_()
        model.mlp_expert.out.bias.view(H, 2 * A)[:, A:] = 1.0  # per action [term | gate]: gate 1, term 0
    x = torch.randn(2, H, A)
    ctx = model.encode_context({"observation.state": torch.zeros(2, A), "task": "t"}, torch.zeros(2, dtype=torch.long))
    v = model.velocity(x, torch.full((2, H), 0.9), ctx)
    torch.testing.assert_close(v, x)


def test_a_checkpoint_written_before_the_experts_existed_loads_as_transformer50(tmp_path):
    old = _model(**LEGACY_ARCHITECTURE)
    folder = save_checkpoint(old, tmp_path / "old")
    cfg = read_json(folder / CONFIG_FILE)
    policy_cfg = cfg["policy"]
    for key in ("expert", "action_patch", "input_skip", "mlp_width", "mlp_depth"):  # as an old config.json
        policy_cfg.pop(key)
    write_json(folder / CONFIG_FILE, cfg)
    loaded = load_checkpoint(folder)
    assert (loaded.config.expert, loaded.config.patch, loaded.config.input_skip) == ("transformer", 1, False)
    batch = {"observation.state": torch.randn(2, A), "task": "t"}
    noise = torch.randn(2, H, A)
    torch.testing.assert_close(loaded.sample(batch, noise=noise), old.eval().sample(batch, noise=noise))
