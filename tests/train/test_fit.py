"""`fit`: overfitting, the schedule, logs and plot, EMA, bf16, resume, generic models."""

from __future__ import annotations

import itertools
import json

import pytest
import torch
from torch import nn

from chi0.policy import FlowMatchingPolicy, PolicyConfig, load_checkpoint
from chi0.policy.synthetic import SyntheticChunkDataset
from chi0.train import TrainConfig, evaluate, fit, lr_lambda
from chi0.train.fit import VAL_SEED_OFFSET

H, E = 12, 4


def _policy(ds, **kw) -> FlowMatchingPolicy:
    cfg = PolicyConfig(state_dim=14, action_dim=14, env_state_dim=E, chunk_length=H, dim=48, depth=2, **kw)
    return FlowMatchingPolicy(cfg, ds.stats())


def _cfg(**kw) -> TrainConfig:
    base = dict(steps=40, batch_size=16, lr=1e-3, warmup_steps=5, log_every=10, val_every=20, plot=False)
    base.update(kw)
    return TrainConfig(**base)


def test_overfits_a_tiny_dataset_loss_falls_tenfold(tmp_path):
    torch.manual_seed(0)
    ds = SyntheticChunkDataset(16, chunk_length=H, env_dim=E, seed=3)
    model = _policy(ds)
    loader = torch.utils.data.DataLoader(ds, batch_size=16)
    before = evaluate(model, loader, batches=1, device=torch.device("cpu"), seed=VAL_SEED_OFFSET)
    result = fit(model, ds, config=_cfg(steps=300, lr=2e-3, warmup_steps=20, val_every=300, plot=True),
                 out_dir=tmp_path, val_data=ds)
    after = evaluate(model, loader, batches=1, device=torch.device("cpu"), seed=VAL_SEED_OFFSET)
    assert after < before / 10, (before, after)
    assert result.val_loss == pytest.approx(after, rel=1e-4)  # fit's validation uses the same fixed RNG
    records = [json.loads(line) for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records][-1] == 300 and records[-1]["val_loss"] is not None
    assert records[-1]["loss"] < records[0]["loss"]
    assert (tmp_path / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((tmp_path / "train_result.json").read_text())
    assert res["job"] == "train" and res["steps"] == 300 and res["samples_per_s"] > 0
    # the final checkpoint in out_dir predicts like the returned model
    loaded = load_checkpoint(tmp_path)
    b = torch.utils.data.default_collate([ds[i] for i in range(2)])
    noise = torch.randn(2, H, 14)
    assert torch.equal(loaded.sample(b, noise=noise), model.eval().sample(b, noise=noise))


def test_warmup_then_cosine_schedule():
    lrs = [lr_lambda(s, warmup=10, total=110, min_ratio=0.1) for s in range(111)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert lrs[60] == pytest.approx(0.1 + 0.9 * 0.5)
    assert lrs[110] == pytest.approx(0.1)
    assert all(a >= b for a, b in itertools.pairwise(lrs[10:]))


class Regressor(nn.Module):
    """Not a policy: anything with compute_loss(batch) trains (the advantage estimator relies on it)."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 1))

    def compute_loss(self, batch):
        return ((self.net(batch["x"]).squeeze(-1) - batch["y"]) ** 2).mean()


class Pairs(torch.utils.data.Dataset):
    def __init__(self, n=64):
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(n, 3, generator=g)
        self.y = torch.tanh(self.x @ torch.tensor([1.0, -2.0, 0.5]))

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i], "y": self.y[i]}


def test_fit_trains_any_module_with_compute_loss_and_ema(tmp_path):
    torch.manual_seed(0)
    model = Regressor()
    before = model.compute_loss({"x": Pairs().x, "y": Pairs().y}).item()
    result = fit(model, Pairs(), config=_cfg(steps=150, lr=1e-2, ema_decay=0.9), out_dir=tmp_path, val_data=Pairs())
    after = model.compute_loss({"x": Pairs().x, "y": Pairs().y}).item()
    assert after < before / 3
    assert (tmp_path / "model.safetensors").is_file()
    assert json.loads((tmp_path / "config.json").read_text())["policy_type"] == "Regressor"
    assert (tmp_path / "training_state" / "ema.safetensors").is_file()
    # the returned model carries the EMA weights, which differ from the raw weights
    from safetensors.torch import load_file

    raw = load_file(tmp_path / "training_state" / "model.safetensors")
    assert not torch.equal(raw["net.0.weight"], model.net[0].weight.detach())
    assert result.best_val_loss is not None and result.best_val_loss <= result.val_loss + 1e-9


def test_fit_rejects_models_without_compute_loss(tmp_path):
    with pytest.raises(TypeError, match="compute_loss"):
        fit(nn.Linear(2, 2), Pairs(), config=_cfg(), out_dir=tmp_path)


def test_bf16_autocast_runs_on_cpu(tmp_path):
    torch.manual_seed(0)
    ds = SyntheticChunkDataset(16, chunk_length=H, env_dim=E)
    model = _policy(ds)
    result = fit(model, ds, config=_cfg(steps=6, mixed_precision="bf16", log_every=3), out_dir=tmp_path)
    assert result.steps == 6 and torch.isfinite(torch.tensor(result.final_loss))
    assert all(p.dtype == torch.float32 for p in model.parameters())  # weights stay fp32


class _Interrupt(RuntimeError):
    pass


def test_resume_continues_exactly_where_the_interrupted_run_stopped(tmp_path):
    ds = SyntheticChunkDataset(32, chunk_length=H, env_dim=E)  # 2 batches per epoch: step 20 ends epoch 9
    cfg = _cfg(steps=40, checkpoint_every=20, val_every=1000)

    def crash(model, folder):
        raise _Interrupt("killed after the step-20 checkpoint")

    torch.manual_seed(0)
    with pytest.raises(_Interrupt):
        fit(_policy(ds), ds, config=cfg, out_dir=tmp_path / "a", save_fn=crash)
    state = json.loads((tmp_path / "a" / "training_state" / "state.json").read_text())
    assert state["step"] == 20
    torch.manual_seed(123)  # a fresh process: different init, which resume must overwrite
    resumed = fit(_policy(ds), ds, config=_cfg(steps=40, checkpoint_every=20, val_every=1000, resume=True),
                  out_dir=tmp_path / "a")
    torch.manual_seed(0)
    straight = fit(_policy(ds), ds, config=cfg, out_dir=tmp_path / "b")
    assert resumed.steps == straight.steps == 40
    for (k, v), w in zip(resumed.model.state_dict().items(), straight.model.state_dict().values()):
        torch.testing.assert_close(v, w, atol=1e-6, rtol=1e-5, msg=k)
    steps = [json.loads(x)["step"] for x in (tmp_path / "a" / "train_log.jsonl").read_text().splitlines()]
    assert steps == [10, 20, 30, 40]
    assert sorted(p.name for p in (tmp_path / "b" / "checkpoints").iterdir()) == ["step_0000020"]


def test_max_time_stops_early_and_still_saves(tmp_path):
    ds = SyntheticChunkDataset(16, chunk_length=H, env_dim=E)
    result = fit(_policy(ds), ds, config=_cfg(steps=100_000, max_time_s=0.5, log_every=2), out_dir=tmp_path)
    assert result.stopped_early and result.steps < 100_000
    assert load_checkpoint(tmp_path).config.chunk_length == H
