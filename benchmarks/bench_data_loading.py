"""Training-read speed: ChunkDataset random access (chunk 50, video cameras) vs naive open-seek-decode per item.

    .venv/bin/python benchmarks/bench_data_loading.py [--episodes 16 --length 150 --size 96x128 --items 600]

Builds a synthetic AV1 video dataset (two cameras) in a temporary folder, then reads the same random
item indices through (a) a naive loader that opens the mp4, seeks and decodes the frame of every camera
for every item, and (b) `chi0.data.ChunkDataset` over shuffled epochs (each episode decoded once, sequentially, into an
LRU cache bounded by `cache_mb`). Checks the decoded frames are identical, and prints ONE JSON line:
items/s of both per training epoch (the first epoch decodes every episode once, later ones read the
cache), the speedups (target >= 5 overall), and the cache's peak bytes against its bound; a run with
the on-disk memmap cache (`cache_dir`) shows the rate when decoded frames must not stay in memory.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CHI0_NO_PROGRESS", "1")

import numpy as np
import torch

from chi0.data import ChunkDataset, Dataset, create_dataset, open_dataset
from chi0.data.video import VideoReader

CAMERAS = ("observation.images.top", "observation.images.left_wrist")


def build(root: Path, episodes: int, length: int, h: int, w: int, fps: int = 50) -> Path:
    feats = {
        "observation.state": {"dtype": "float32", "shape": [14], "names": None},
        "action": {"dtype": "float32", "shape": [14], "names": None},
        **{c: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]} for c in CAMERAS},
    }
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (h, w, 3)).astype(np.int16)
    writer = create_dataset(root, fps=fps, features=feats, robot_type="aloha")
    for ep in range(episodes):
        for t in range(length):
            img = np.clip(np.roll(base, shift=t + 3 * ep, axis=1) // 2 + 60, 0, 255).astype(np.uint8)
            writer.add_frame({
                "observation.state": np.full(14, ep * 1000 + t, np.float32),
                "action": np.full(14, -(ep * 1000 + t), np.float32),
                CAMERAS[0]: img, CAMERAS[1]: img[:, ::-1].copy(), "task": "bench",
            })
        writer.save_episode()
    return writer.finalize()


def naive_item(ds: Dataset, g: int, chunk: int) -> dict[str, torch.Tensor]:
    """What a loader without caching does: open each camera's mp4, seek, decode one frame, close."""
    e, t = ds.locate(g)
    start, end = int(ds.episode_from_index[e]), int(ds.episode_from_index[e + 1]) - 1
    cols = ds.columns()
    q = np.arange(g, g + chunk)
    item = {"observation.state": torch.from_numpy(np.array(cols["observation.state"][g])),
            "action": torch.from_numpy(cols["action"][np.clip(q, start, end)]),
            "action_is_pad": torch.from_numpy(q > end)}
    for cam in CAMERAS:
        reader = VideoReader()
        path, t0 = ds.video_location(cam, e)
        img = reader.read(path, [t0 + t / ds.fps], ds.fps)[0]
        reader.close()
        item[cam] = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().div_(255.0)
    return item


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--length", type=int, default=150)
    ap.add_argument("--size", default="96x128", help="HxW of each camera")
    ap.add_argument("--items", type=int, default=400, help="random items the naive loader reads (its rate)")
    ap.add_argument("--epochs", type=int, default=3, help="shuffled passes ChunkDataset makes over all frames")
    ap.add_argument("--chunk", type=int, default=50)
    ap.add_argument("--cache-mb", type=float, default=512.0)
    ap.add_argument("--root", default=None, help="reuse/build the dataset here instead of a temp folder")
    args = ap.parse_args()
    torch.set_num_threads(1)
    h, w = (int(x) for x in args.size.lower().split("x"))
    tmp = tempfile.TemporaryDirectory(prefix="chi0-bench-data-")
    root = Path(args.root) if args.root else Path(tmp.name) / "ds"
    t0 = time.perf_counter()
    if not (root / "meta" / "info.json").is_file():
        build(root, args.episodes, args.length, h, w)
    build_s = time.perf_counter() - t0
    ds = open_dataset(root)
    rng = np.random.default_rng(1)
    sample = rng.integers(0, ds.num_frames, args.items)

    # (a) naive: its cost per item does not depend on what was read before, so a sample measures it
    t0 = time.perf_counter()
    naive = [naive_item(ds, int(g), args.chunk) for g in sample]
    naive_rate = args.items / (time.perf_counter() - t0)

    def epochs(cd: ChunkDataset) -> list[float]:
        """items/s of each of `--epochs` shuffled passes over every frame (what training does)."""
        rates = []
        for _ in range(args.epochs):
            order = rng.permutation(ds.num_frames)
            t0 = time.perf_counter()
            for g in order:
                cd[int(g)]
            rates.append(ds.num_frames / (time.perf_counter() - t0))
        return rates

    # (b) ChunkDataset with the in-memory LRU episode cache
    cd = ChunkDataset(ds, args.chunk, cache_mb=args.cache_mb)
    mem_rates = epochs(cd)
    identical = all(torch.equal(a[k], cd[int(g)][k]) for a, g in zip(naive, sample, strict=True)
                    for k in (*CAMERAS, "action", "action_is_pad", "observation.state"))
    peak_ok = cd.cache.bytes <= cd.cache.max_bytes

    # (c) ChunkDataset with the on-disk memmap cache (process memory does not grow with the dataset)
    with tempfile.TemporaryDirectory(prefix="chi0-bench-cache-") as cache_dir:
        disk = ChunkDataset(ds, args.chunk, cache_dir=cache_dir)
        disk_rates = epochs(disk)
        identical = identical and all(torch.equal(a[k], disk[int(g)][k]) for a, g in zip(naive, sample, strict=True)
                                      for k in CAMERAS)

    total = lambda rates: args.epochs / sum(1.0 / r for r in rates)  # noqa: E731
    result = {
        "bench": "data_loading", "episodes": ds.num_episodes, "frames": ds.num_frames, "cameras": len(CAMERAS),
        "image_hw": [h, w], "chunk": args.chunk, "epochs": args.epochs, "build_s": round(build_s, 2),
        "naive_items_per_s": round(naive_rate, 1),
        "chunk_items_per_s_by_epoch": [round(r, 1) for r in mem_rates],
        "speedup_first_epoch": round(mem_rates[0] / naive_rate, 2),
        "speedup_later_epochs": round(mem_rates[-1] / naive_rate, 2),
        "speedup_overall": round(total(mem_rates) / naive_rate, 2),
        "disk_cache_items_per_s_by_epoch": [round(r, 1) for r in disk_rates],
        "disk_cache_speedup_overall": round(total(disk_rates) / naive_rate, 2),
        "frames_identical": bool(identical),
        "cache_mb": args.cache_mb, "cache_peak_mb": round(cd.cache.bytes / 2**20, 2), "cache_within_bound": peak_ok,
        "target_speedup": 5.0,
    }
    print(json.dumps(result))
    return 0 if identical and peak_ok else 1


if __name__ == "__main__":
    sys.exit(main())
