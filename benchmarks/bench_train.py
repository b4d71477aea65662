"""Training throughput and quality per CPU-second: today's default policy against the legacy one (issue 25).

Both train on the same episodes of one dataset in this process, in alternating time slices, so a
busy machine slows both alike and the ratios stay meaningful:

- throughput: `samples_per_s_old` (the `transformer50` preset — 50 action tokens — fed item by item
  and collated at batch 64, as `chi0 train` did before) vs `samples_per_s_new` (the default preset fed
  by `BatchedChunks` at the batch size and learning rate it was tuned with, `PRESET_OPTIM`), and their
  ratio `speedup`;
- quality: each trains for the same wall time — the baseline `--old-steps` steps, the new model the
  steps the measured speed ratio buys in that time (`old_steps × speedup`), each with its cosine
  schedule sized to its own steps (at equal wall time the new model sees `speedup` times the samples); counting steps rather than timing slices keeps a machine whose
  load changes from handing one model more of the budget. `val_loss_old` / `val_loss_new` is then
  the flow-matching loss on held-out episodes with the same fixed noise and flow times for both.

Prints one JSON line. Target: speedup >= 5 with val_loss_new <= val_loss_old.

    .venv/bin/python benchmarks/bench_train.py [--dataset DIR] [--old-steps 1000] [--threads 1] [--batch-size N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch


def _collect(out: Path, episodes: int) -> Path:
    from chi0.sim.collect import CollectConfig, collect

    collect(out, CollectConfig(task="transfer_cube", episodes=episodes, obs="state", seed=0, workers=2,
                               operators="better:0.3,okay:0.4,worse:0.3", only_success=True))
    return out


class _Run:
    """One model, its optimiser, schedule and loader, advanced a time slice at a time."""

    def __init__(self, name: str, preset: str, dataset: Path, *, batched: bool, batch_size: int, lr: float,
                 seed: int) -> None:
        from chi0.data import BatchedChunks, collate_batch
        from chi0.train import TrainConfig
        from chi0.train.policy import build_policy_for_dataset
        from chi0.train.presets import policy_preset

        self.name, self.batch_size = name, batch_size
        cfg = TrainConfig(batch_size=batch_size, lr=lr, seed=seed, policy=policy_preset(preset))
        self.model, train, val, _ = build_policy_for_dataset(dataset, cfg)
        data = BatchedChunks(train) if batched else train
        gen = torch.Generator().manual_seed(seed)
        self.loader = torch.utils.data.DataLoader(data, batch_size=batch_size, shuffle=True, drop_last=True,
                                                  generator=gen, collate_fn=collate_batch)
        self.val = torch.utils.data.DataLoader(BatchedChunks(val), batch_size=batch_size, collate_fn=collate_batch)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=lr, weight_decay=1e-4, betas=(0.9, 0.95))
        self.lr, self.total, self.step, self.busy_s = lr, 1, 0, 0.0
        self._it = iter(self.loader)

    def _batch(self) -> Any:
        try:
            return next(self._it)
        except StopIteration:
            self._it = iter(self.loader)
            return next(self._it)

    def train_for(self, seconds: float, max_steps: int | None = None) -> None:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds and (max_steps is None or self.step < max_steps):
            frac = min(1.0, self.step / max(1, self.total))
            for g in self.opt.param_groups:  # cosine to 5 % over the steps this run's budget buys
                g["lr"] = self.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
            loss = self.model.compute_loss(self._batch())
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
            self.opt.step()
            self.opt.zero_grad(set_to_none=True)
            self.step += 1
        self.busy_s += time.perf_counter() - t0

    def samples_per_s(self) -> float:
        return self.step * self.batch_size / max(self.busy_s, 1e-9)

    @torch.no_grad()
    def val_loss(self, batches: int = 16) -> float:
        from chi0.train.fit import VAL_SEED_OFFSET, evaluate

        return evaluate(self.model, self.val, batches=batches, device=torch.device("cpu"), seed=VAL_SEED_OFFSET)


def _interleave(runs: list[_Run], seconds: float, slice_s: float) -> None:
    spent = 0.0
    while spent < seconds:
        for r in runs:
            r.train_for(min(slice_s, seconds - spent))
        spent += slice_s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, help="state-observation LeRobot dataset (default: 40 mixed-operator "
                                                 "transfer_cube episodes collected into a temp folder)")
    ap.add_argument("--old-steps", type=int, default=1000, help="training steps of the baseline; the new model "
                                                               "gets the steps its speed buys in the same time")
    ap.add_argument("--throughput-s", type=float, default=20.0, help="wall time each model gets to measure speed")
    ap.add_argument("--slice-s", type=float, default=2.0, help="length of one alternating time slice")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch-size", type=int, help="one batch size for both (default: each preset's tuned one)")
    ap.add_argument("--old", default="transformer50", help="baseline policy preset")
    ap.add_argument("--new", default="default", help="policy preset under test")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.environ.setdefault("CHI0_NO_PROGRESS", "1")
    torch.set_num_threads(args.threads)
    from chi0.train.presets import preset_optim

    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset or _collect(Path(tmp) / "demos", 40)

        optim = {name: preset_optim(preset) for name, preset in (("old", args.old), ("new", args.new))}
        batch = {name: args.batch_size or o.batch_size for name, o in optim.items()}

        def pair() -> list[_Run]:
            return [_Run(name, preset, dataset, batched=name == "new", batch_size=batch[name], lr=optim[name].lr,
                         seed=args.seed) for name, preset in (("old", args.old), ("new", args.new))]

        speed = pair()
        for r in speed:
            r.train_for(1.0)  # warm-up (allocator, first-call overheads)
            r.step, r.busy_s = 0, 0.0
        _interleave(speed, args.throughput_s, args.slice_s)
        sps = {r.name: r.samples_per_s() for r in speed}

        quality = pair()
        for r in quality:
            # the steps its speed buys in the baseline's wall time
            r.total = max(1, round(args.old_steps * batch["old"] / batch[r.name] * sps[r.name] / sps["old"]))
            r.train_for(math.inf, max_steps=r.total)
        val = {r.name: r.val_loss() for r in quality}
        figures = {
            "bench": "train", "dataset": str(args.dataset or "transfer_cube mixed operators, 40 attempts"),
            "old": args.old, "new": args.new, "threads": args.threads,
            "batch_size_old": batch["old"], "batch_size_new": batch["new"],
            "lr_old": optim["old"].lr, "lr_new": optim["new"].lr,
            "params_old": sum(p.numel() for p in quality[0].model.parameters()),
            "params_new": sum(p.numel() for p in quality[1].model.parameters()),
            "samples_per_s_old": round(sps["old"], 1), "samples_per_s_new": round(sps["new"], 1),
            "speedup": round(sps["new"] / sps["old"], 2),
            "steps_old": quality[0].step, "steps_new": quality[1].step,
            "equal_time_s": round(args.old_steps * batch["old"] / sps["old"], 1),
            "val_loss_old": round(val["old"], 5), "val_loss_new": round(val["new"], 5),
            "target_met": bool(sps["new"] / sps["old"] >= 5 and val["new"] <= val["old"]),
        }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
