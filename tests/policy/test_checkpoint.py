"""Checkpoint folders, `load_policy` and the Policy protocol adapter, including bad input."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from chi0.policy import (
    FlowMatchingPolicy,
    Policy,
    ResNetBackbone,
    load_backbone,
    load_checkpoint,
    load_policy,
    load_stats,
    save_backbone,
    save_checkpoint,
)
from chi0.policy.synthetic import SyntheticChunkDataset

from .policy_helpers import A, E, H, batch_of, small_config

CAM = "observation.images.top"


def _obs(state_dim=14, env_dim=E, image=None):
    obs = {"observation.state": np.linspace(-1, 1, state_dim).astype(np.float32),
           "observation.environment_state": np.ones(env_dim, np.float32), "task": "reach the goal"}
    if image is not None:
        obs[CAM] = image
    return obs


def test_save_load_round_trip_is_bit_exact_and_predicts_identically(tmp_path, trained_adv, adv_data):
    folder = save_checkpoint(trained_adv, tmp_path / "ckpt", extra={"note": "x"})
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["chi0_checkpoint"] == 1 and cfg["policy_type"] == "flow_matching"
    loaded = load_checkpoint(folder)
    for k, v in trained_adv.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    b = batch_of(adv_data, 3)
    noise = torch.randn(3, H, A)
    assert torch.equal(trained_adv.sample(b, noise=noise, indicator="positive"),
                       loaded.sample(b, noise=noise, indicator="positive"))
    # stats live only in stats.safetensors (flat <feature>/<stat>), not among the weights
    assert not any(k.startswith(("state_norm", "action_norm")) for k in load_file(folder / "model.safetensors"))
    stats = load_stats(folder / "stats.safetensors")
    np.testing.assert_allclose(stats["action"]["mean"], adv_data.stats()["action"]["mean"].numpy(), rtol=1e-6)


def test_load_policy_implements_the_protocol_and_is_reproducible_with_a_seed(tmp_path, trained_adv):
    folder = save_checkpoint(trained_adv, tmp_path / "ckpt")
    p1, p2 = load_policy(folder, seed=7), load_policy(folder, seed=7)
    assert isinstance(p1, Policy)
    md = p1.metadata
    assert (md.action_dim, md.chunk_length, md.state_dim) == (A, H, 14)
    assert md.extra["advantage_conditioned"] is True
    c1 = p1.predict_chunk(_obs(), indicator="positive")
    assert c1.shape == (H, A) and c1.dtype == np.float32
    np.testing.assert_array_equal(c1, p2.predict_chunk(_obs(), indicator="positive"))
    prefix = c1[4:] + 0.5
    c2 = p1.predict_chunk(_obs(), prefix=prefix, delay=2, indicator="positive")  # training-time RTC model
    np.testing.assert_array_equal(c2[:2], prefix[:2])


def test_observation_errors_name_the_key_and_shape(tmp_path):
    ds = SyntheticChunkDataset(4, chunk_length=H, env_dim=E, cameras=(CAM,), image_hw=(24, 32))
    model = FlowMatchingPolicy(small_config(cameras=[CAM], image_shape=[3, 24, 32]), ds.stats())
    policy = load_policy(save_checkpoint(model, tmp_path / "ckpt"), seed=0)
    img = np.zeros((24, 32, 3), np.uint8)
    assert policy.predict_chunk(_obs(image=img)).shape == (H, A)
    assert policy.metadata.cameras == ("top",)
    with pytest.raises(KeyError, match=CAM):
        policy.predict_chunk(_obs())
    with pytest.raises(ValueError, match=r"observation.images.top.*\[24, 32, 3\].*\[48, 64, 3\]"):
        policy.predict_chunk(_obs(image=np.zeros((48, 64, 3), np.uint8)))
    with pytest.raises(ValueError, match=r"observation.state.*\[14\]"):
        policy.predict_chunk(_obs(state_dim=12, image=img))
    obs = _obs(image=img)
    del obs["observation.environment_state"]
    with pytest.raises(KeyError, match="observation.environment_state"):
        policy.predict_chunk(obs)
    with pytest.raises(ValueError, match="prefix"):
        policy.predict_chunk(_obs(image=img), prefix=np.zeros((5, 3), np.float32))
    with pytest.raises(ValueError, match="indicator"):
        policy.predict_chunk(_obs(image=img), indicator="great")


def test_checkpoint_folder_errors_name_the_file(tmp_path, trained_adv):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_policy(tmp_path / "nowhere")
    good = save_checkpoint(trained_adv, tmp_path / "good")
    for name in ("config.json", "model.safetensors", "stats.safetensors"):
        bad = save_checkpoint(trained_adv, tmp_path / f"no_{name}")
        (bad / name).unlink()
        with pytest.raises(FileNotFoundError, match=name.replace(".", r"\.")):
            load_checkpoint(bad)
    # weights from a differently sized model: mismatch names the file and the tensor
    other = FlowMatchingPolicy(small_config(dim=32, heads=4))
    save_file({k: v.contiguous() for k, v in other.state_dict().items()}, str(good / "model.safetensors"))
    with pytest.raises(ValueError, match=r"model\.safetensors.*tensor"):
        load_checkpoint(good)
    good = save_checkpoint(trained_adv, tmp_path / "good2")
    state = load_file(good / "model.safetensors")
    missing = sorted(state)[-1]  # any tensor of the architecture
    state.pop(missing)
    save_file(state, str(good / "model.safetensors"))
    with pytest.raises(KeyError, match=re.escape(missing)):
        load_checkpoint(good)
    good = save_checkpoint(trained_adv, tmp_path / "good3")
    stats = load_file(good / "stats.safetensors")
    stats.pop("action/mean")
    save_file(stats, str(good / "stats.safetensors"))
    with pytest.raises(KeyError, match=r"stats\.safetensors.*mean"):
        load_checkpoint(good)
    (good / "config.json").write_text(json.dumps({"policy_type": "flow_matching"}))
    with pytest.raises(ValueError, match="not a chi0 checkpoint"):
        load_checkpoint(good)


def test_sharded_weights_load_through_the_index(tmp_path, trained_adv, adv_data):
    folder = save_checkpoint(trained_adv, tmp_path / "sharded")
    state = load_file(folder / "model.safetensors")
    keys = sorted(state)
    half = len(keys) // 2
    shards = {"model-00001-of-00002.safetensors": keys[:half], "model-00002-of-00002.safetensors": keys[half:]}
    for name, ks in shards.items():
        save_file({k: state[k] for k in ks}, str(folder / name))
    (folder / "model.safetensors.index.json").write_text(json.dumps(
        {"weight_map": {k: name for name, ks in shards.items() for k in ks}}))
    (folder / "model.safetensors").unlink()
    loaded = load_checkpoint(folder)
    b = batch_of(adv_data, 2)
    noise = torch.randn(2, H, A)
    assert torch.equal(loaded.sample(b, noise=noise), trained_adv.sample(b, noise=noise))


def test_pretrained_backbone_loads_from_a_folder_and_travels_in_the_checkpoint(tmp_path):
    torch.manual_seed(0)
    bcfg = {"architecture": "chi0_resnet", "widths": [8, 16], "blocks": [1, 1]}
    backbone = ResNetBackbone(bcfg["widths"], bcfg["blocks"])
    with torch.no_grad():  # make BN statistics non-trivial so a wrong load would show
        for m in backbone.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    bdir = save_backbone(tmp_path / "backbone", backbone, bcfg)
    loaded_bb, _ = load_backbone(bdir)
    for k, v in backbone.state_dict().items():
        assert torch.equal(v, loaded_bb.state_dict()[k])

    ds = SyntheticChunkDataset(8, chunk_length=H, env_dim=E, cameras=(CAM,), image_hw=(32, 32))
    cfg = small_config(cameras=[CAM], image_shape=[3, 32, 32], image_encoder="backbone", backbone_path=str(bdir))
    model = FlowMatchingPolicy(cfg, ds.stats())
    assert torch.equal(model.backbone.conv1.weight, backbone.conv1.weight)
    assert not any(p.requires_grad for p in model.backbone.parameters())  # frozen by default
    loss = model.compute_loss(batch_of(ds, 8))
    loss.backward()
    assert model.image_encoders[0].weight.grad is not None
    # the checkpoint carries the backbone: loading it needs neither the folder nor its config
    ck = save_checkpoint(model.eval(), tmp_path / "ckpt")
    (bdir / "model.safetensors").unlink()
    again = load_checkpoint(ck)
    b = batch_of(ds, 2)
    noise = torch.randn(2, H, A)
    assert torch.equal(again.sample(b, noise=noise), model.sample(b, noise=noise))


def test_backbone_folder_errors_name_file_and_tensor(tmp_path):
    bcfg = {"architecture": "chi0_resnet", "widths": [8], "blocks": [1]}
    bdir = save_backbone(tmp_path / "bb", ResNetBackbone([8], [1]), bcfg)
    state = load_file(bdir / "model.safetensors")
    state["conv1.weight"] = torch.zeros(4, 3, 7, 7)
    save_file(state, str(bdir / "model.safetensors"))
    with pytest.raises(ValueError, match=r"conv1\.weight.*shape"):
        load_backbone(bdir)
    (bdir / "config.json").write_text(json.dumps({"architecture": "vit_huge"}))
    with pytest.raises(ValueError, match="vit_huge"):
        load_backbone(bdir)
