"""`train_policy` and `chi0 train` on small datasets written with `chi0.data.create_dataset`."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from chi0.cli.main import main as cli_main
from chi0.data import create_dataset, open_dataset
from chi0.policy import PolicyConfig, load_checkpoint, load_policy, read_checkpoint_config
from chi0.train import TrainConfig, apply_overrides, train_policy
from chi0.train.policy import split_episodes

CAM = "observation.images.top"


def _write(root, *, episodes=4, length=24, advantage=False, camera=False, suffix_tasks=False):
    feats = {"observation.state": {"dtype": "float32", "shape": [14], "names": None},
             "observation.environment_state": {"dtype": "float32", "shape": [3], "names": None},
             "action": {"dtype": "float32", "shape": [14], "names": None}}
    if advantage:
        feats["advantage_indicator"] = {"dtype": "bool", "shape": [1], "names": None}
    if camera:
        feats[CAM] = {"dtype": "image", "shape": [16, 20, 3], "names": ["height", "width", "channels"]}
    w = create_dataset(root, 50, feats)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        goal = rng.normal(size=3).astype(np.float32)
        s = np.zeros(14, np.float32)
        for t in range(length):
            a = (s + 0.2 * (np.resize(goal, 14) - s)).astype(np.float32)
            frame = {"observation.state": s, "observation.environment_state": goal, "action": a,
                     "task": "reach" + (f", Advantage: {'positive' if e % 2 else 'negative'}" if suffix_tasks else "")}
            if advantage:
                frame["advantage_indicator"] = np.array([t % 3 == 0])
            if camera:
                frame[CAM] = rng.integers(0, 255, (16, 20, 3), dtype=np.uint8)
            w.add_frame(frame)
            s = a
        w.save_episode()
    return w.finalize()


def _cfg(**kw) -> TrainConfig:
    return TrainConfig(**{"steps": 30, "batch_size": 16, "lr": 1e-3, "warmup_steps": 3, "log_every": 10,
                          "val_every": 15, "plot": False, "policy": PolicyConfig(chunk_length=8, dim=32, depth=1), **kw})


def test_train_policy_sizes_the_model_from_the_dataset_and_holds_out_episodes(tmp_path):
    root = _write(tmp_path / "ds", camera=True)
    result = train_policy(root, tmp_path / "run", _cfg(val_fraction=0.25))
    assert result.steps == 30 and result.val_loss is not None
    model = load_checkpoint(tmp_path / "run")
    cfg = model.config
    assert (cfg.state_dim, cfg.action_dim, cfg.env_state_dim) == (14, 14, 3)
    assert cfg.cameras == [CAM] and cfg.image_shape == [3, 16, 20] and cfg.control_rate_hz == 50
    assert not cfg.advantage_conditioned
    extra = read_checkpoint_config(tmp_path / "run")["extra"]
    assert len(extra["val_episodes"]) == 1 and sorted(extra["train_episodes"] + extra["val_episodes"]) == [0, 1, 2, 3]
    # stats come from the training episodes only
    ds = open_dataset(root)
    cols = ds.columns()
    train_rows = np.isin(cols["episode_index"], extra["train_episodes"])
    np.testing.assert_allclose(model.action_norm.mean.numpy(), cols["action"][train_rows].mean(0), rtol=1e-4,
                               atol=1e-5)
    policy = load_policy(tmp_path / "run", seed=0)
    obs = {"observation.state": np.zeros(14, np.float32), "observation.environment_state": np.zeros(3, np.float32),
           CAM: np.zeros((16, 20, 3), np.uint8), "task": "reach"}
    assert policy.predict_chunk(obs).shape == (8, 14)


def test_advantage_column_switches_on_conditioning_and_state_only_training(tmp_path):
    root = _write(tmp_path / "ds", advantage=True)
    train_policy(root, tmp_path / "run", _cfg(cameras=[], use_environment_state=False))
    cfg = load_checkpoint(tmp_path / "run").config
    assert cfg.advantage_conditioned and cfg.indicator_dropout == 0.3
    assert cfg.env_state_dim == 0 and cfg.cameras == []
    with pytest.raises(KeyError, match="advantage_indicator"):
        train_policy(_write(tmp_path / "plain"), tmp_path / "run2", _cfg(advantage="on"))


def test_advantage_prompts_switch_on_conditioning_and_delta_actions_get_chunk_stats(tmp_path):
    root = _write(tmp_path / "ds", suffix_tasks=True)
    cfg = _cfg()
    cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, action_mode="delta"))
    train_policy(root, tmp_path / "run", cfg)
    model = load_checkpoint(tmp_path / "run")
    assert model.config.advantage_conditioned and model.config.tasks == ["reach"]
    # delta stats: chunk actions minus the current state, so far from the absolute action mean
    ds = open_dataset(root)
    abs_mean = ds.columns()["action"].mean(0)
    assert not np.allclose(model.action_norm.mean.numpy(), abs_mean, atol=1e-2)


def test_split_episodes_is_seeded_and_disjoint():
    tr, va = split_episodes(10, 0.2, seed=1)
    assert len(va) == 2 and not set(tr) & set(va) and sorted(tr + va) == list(range(10))
    assert split_episodes(10, 0.2, seed=1) == (tr, va)
    assert split_episodes(1, 0.5, seed=0) == ([0], [])


def test_overrides_parse_types_and_reject_unknown_fields():
    cfg = apply_overrides(TrainConfig(), ["steps=12", "lr=1e-3", "policy.dim=64", "cameras=[]", "ema_decay=0.99",
                                          "resume=true", "policy.rtc_schedule=linear"])
    assert (cfg.steps, cfg.lr, cfg.policy.dim, cfg.cameras, cfg.ema_decay, cfg.resume) == \
        (12, 1e-3, 64, [], 0.99, True)
    assert cfg.policy.rtc_schedule == "linear"
    with pytest.raises(KeyError, match="nope"):
        apply_overrides(TrainConfig(), ["policy.nope=1"])
    with pytest.raises(ValueError, match="mixed_precision"):
        apply_overrides(TrainConfig(), ["mixed_precision=fp8"])


def test_cli_trains_and_reports_errors_in_one_line(tmp_path, capsys):
    root = _write(tmp_path / "ds", episodes=2)
    code = cli_main(["train", "--dataset", str(root), "--out", str(tmp_path / "run"), "--steps", "5",
                     "policy.dim=32", "policy.depth=1", "policy.chunk_length=8", "plot=false"])
    assert code == 0
    out = capsys.readouterr().out
    assert out.startswith("train: steps=5")
    assert json.loads((tmp_path / "run" / "train_result.json").read_text())["steps"] == 5
    assert cli_main(["train", "--dataset", str(tmp_path / "missing"), "--out", str(tmp_path / "r2")]) == 1
    assert "missing" in capsys.readouterr().err


def test_init_checkpoint_fine_tunes_from_the_base_weights(tmp_path):
    """A fine-tune starts exactly at the base's weights; a base of another shape is refused by name."""
    import dataclasses

    import numpy as np
    import pytest
    import torch

    from chi0.data import create_dataset
    from chi0.policy import load_state_dict
    from chi0.train import TrainConfig
    from chi0.train.policy import build_policy_for_dataset, train_policy

    def write(root, dim):
        feats = {"observation.state": {"dtype": "float32", "shape": [dim], "names": None},
                 "action": {"dtype": "float32", "shape": [dim], "names": None}}
        w = create_dataset(root, fps=50, features=feats)
        rng = np.random.default_rng(dim)
        for _ in range(3):
            for t in range(30):
                w.add_frame({"observation.state": rng.normal(size=dim).astype(np.float32),
                             "action": np.full(dim, t / 30, np.float32), "task": "reach"})
            w.save_episode()
        w.finalize()
        return root

    data = write(tmp_path / "d14", 14)
    cfg = TrainConfig(steps=3, batch_size=8, plot=False, val_fraction=0.0)
    cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, chunk_length=10))
    base = train_policy(data, tmp_path / "base", cfg).checkpoint
    torch.rand(7)  # whatever ran before must not change what the same seed trains
    again = train_policy(data, tmp_path / "again", cfg).checkpoint
    assert all(torch.equal(v, load_state_dict(again)[k]) for k, v in load_state_dict(base).items())
    model, *_ = build_policy_for_dataset(data, dataclasses.replace(cfg, init_checkpoint=str(base), seed=7))
    base_state = load_state_dict(base)
    for key, value in model.state_dict().items():
        if key in base_state:
            assert torch.equal(value, base_state[key]), key
    other = write(tmp_path / "d7", 7)
    with pytest.raises(ValueError, match="does not fit this model"):
        build_policy_for_dataset(other, dataclasses.replace(cfg, init_checkpoint=str(base)))
