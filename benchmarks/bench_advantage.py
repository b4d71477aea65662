"""Speed of Stage Advantage's hot paths, as ratios against a naive baseline run in the same process.

- labelling: batched `compute_advantages` (batch 1024) vs one frame pair per forward pass;
- pair sampling: `PairDataset.__getitems__` batches vs per-item access + default collate.

Prints ONE JSON line. Usage: `.venv/bin/python benchmarks/bench_advantage.py`.
"""

from __future__ import annotations

import json
import os
import time

import torch

os.environ.setdefault("CHI0_NO_PROGRESS", "1")


def _time(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    from chi0.advantage import compute_advantages, synthetic_episodes
    from chi0.advantage.model import AdvantageEstimator, EstimatorConfig
    from chi0.advantage.pairs import PairDataset, collate_pairs

    torch.set_num_threads(1)
    table, _ = synthetic_episodes(4, num_stages=3, min_stage_len=60, max_stage_len=80, seed=0)
    frames = sum(table.lengths)
    model = AdvantageEstimator(EstimatorConfig(variant="stage", state_dim=table.state_dim, num_stages=3,
                                               hidden_dim=256)).eval()
    small = table.subset([0])
    t_batched = _time(lambda: compute_advantages(model, table, interval=50, batch_size=1024, show_progress=False))
    t_single = _time(lambda: compute_advantages(model, small, interval=50, batch_size=1, show_progress=False), 1)
    single_fps = small.lengths[0] / t_single
    batched_fps = frames / t_batched

    pairs = PairDataset(table, "stage", length=128 * 40)
    batched_loader = torch.utils.data.DataLoader(pairs, batch_size=128, collate_fn=collate_pairs)

    class PerItem(torch.utils.data.Dataset):
        def __len__(self) -> int:
            return len(pairs)

        def __getitem__(self, i: int):
            return pairs[i]

    item_loader = torch.utils.data.DataLoader(PerItem(), batch_size=128)
    t_pairs_batched = _time(lambda: [b for b in batched_loader])
    t_pairs_item = _time(lambda: [b for b in item_loader], 1)
    print(json.dumps({
        "bench": "advantage",
        "label_frames_per_s_batched": round(batched_fps, 1),
        "label_frames_per_s_single": round(single_fps, 1),
        "label_speedup_vs_single": round(batched_fps / single_fps, 2),
        "pairs_per_s_batched": round(len(pairs) / t_pairs_batched, 1),
        "pairs_per_s_per_item": round(len(pairs) / t_pairs_item, 1),
        "pair_sampling_speedup_vs_per_item": round(t_pairs_item / t_pairs_batched, 2),
        "torch_threads": torch.get_num_threads(),
    }))


if __name__ == "__main__":
    main()
