"""Speed of the built-in policy on CPU: training samples/s and inference ms per chunk.

Everything is measured in this process against the same model without the features that
cost time, so the ratios are what to read (absolute numbers depend on the machine load):

- training: default config with EMA + advantage conditioning + training-time RTC vs the
  plain model (no EMA, no indicator, no training-time RTC);
- inference (10 Euler steps, batch 1): plain sampling vs CFG (two velocity passes per
  step), RTC guidance (a VJP per step), training-time RTC (prefix held clean).

    .venv/bin/python benchmarks/bench_policy_speed.py [--threads 1] [--steps 30]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np
import torch


def _train_sps(model, ds, cfg_kw, steps: int) -> float:
    from chi0.train import TrainConfig, fit

    with tempfile.TemporaryDirectory() as out:
        res = fit(model, ds, config=TrainConfig(steps=steps, log_every=steps, val_every=10**9, plot=False, **cfg_kw),
                  out_dir=out)
    return res.samples_per_s


def _ms_per_chunk(fn, reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1000)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=30, help="training steps per measurement")
    ap.add_argument("--reps", type=int, default=20, help="inference calls per measurement")
    args = ap.parse_args()
    os.environ.setdefault("CHI0_NO_PROGRESS", "1")
    torch.set_num_threads(args.threads)
    from chi0.policy import FlowMatchingPolicy, PolicyConfig
    from chi0.policy.synthetic import SyntheticChunkDataset
    from chi0.train import TrainConfig

    default = PolicyConfig()
    h, env_dim = default.chunk_length, 7
    ds = SyntheticChunkDataset(512, chunk_length=h, env_dim=env_dim, advantage=True)
    base_cfg = PolicyConfig(env_state_dim=env_dim)
    full_cfg = PolicyConfig(env_state_dim=env_dim, advantage_conditioned=True, train_rtc_max_delay=8)
    bs = TrainConfig().batch_size

    torch.manual_seed(0)
    plain_sps = _train_sps(FlowMatchingPolicy(base_cfg, ds.stats()), ds, {"batch_size": bs}, args.steps)
    torch.manual_seed(0)
    full_sps = _train_sps(FlowMatchingPolicy(full_cfg, ds.stats()), ds, {"batch_size": bs, "ema_decay": 0.999},
                          args.steps)

    model = FlowMatchingPolicy(full_cfg, ds.stats()).eval()
    batch = torch.utils.data.default_collate([ds[0]])
    batch.pop("advantage_indicator")
    prefix = torch.randn(h - 10, 14)
    plain = _ms_per_chunk(lambda: model.sample(batch), args.reps)
    cfg = _ms_per_chunk(lambda: model.sample(batch, indicator="positive", cfg_scale=1.5), args.reps)
    guided = _ms_per_chunk(lambda: model.sample(batch, prefix=prefix, delay=5, rtc="guidance"), args.reps)
    trained = _ms_per_chunk(lambda: model.sample(batch, prefix=prefix, delay=5, rtc="training"), args.reps)
    print(json.dumps({
        "bench": "policy_speed", "threads": args.threads, "batch_size": bs, "chunk_length": h,
        "num_steps": default.num_steps, "dim": default.dim, "depth": default.depth,
        "train_samples_per_s_plain": round(plain_sps, 1), "train_samples_per_s_full": round(full_sps, 1),
        "train_speed_ratio_full_vs_plain": round(full_sps / plain_sps, 3),
        "infer_ms_plain": round(plain, 2), "infer_ms_cfg": round(cfg, 2), "infer_ms_rtc_guidance": round(guided, 2),
        "infer_ms_rtc_training": round(trained, 2),
        "infer_ratio_cfg_vs_plain": round(cfg / plain, 3), "infer_ratio_rtc_guidance_vs_plain": round(guided / plain, 3),
        "infer_ratio_rtc_training_vs_plain": round(trained / plain, 3),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
