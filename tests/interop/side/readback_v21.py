"""Open v2.1 datasets with LeRobot 0.3.3 (the last release that reads and writes v2.1) and report what it returns.

    python readback_v21.py --samples N[,N...] DATASET [DATASET ...]

Runs in the 0.3.3 side venv, without chi0. Per dataset: `LeRobotDataset(root=...)` (its own metadata,
timestamp-sync and video checks run), its counts, tasks and episodes, every numeric column of every frame
as LeRobot's `hf_dataset` returns it, its per-episode statistics (`meta.episodes_stats`) and their
aggregate (`meta.stats`), and for the first, a middle and the last frame the item LeRobot builds (camera
per-channel means on 0..1, the task string). `--samples` also reports LeRobot's own `sample_indices(n)`
(the frames its image statistics use). Prints one JSON line.
"""

import json
import sys

import _shim  # noqa: F401  (must come first)
import numpy as np
import torch
from lerobot.datasets.compute_stats import sample_indices
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def _plain(v):
    if isinstance(v, torch.Tensor | np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def report(root: str) -> dict:
    ds = LeRobotDataset("chi0/readback_v21", root=root)
    meta = ds.meta
    cams = list(meta.camera_keys)
    numeric = [k for k, f in meta.features.items() if f["dtype"] not in ("image", "video", "string")]
    table = ds.hf_dataset.with_format(None)[:]
    items = {}
    n = len(ds)
    for g in sorted({0, n // 2, n - 1}):
        item = ds[g]
        items[str(g)] = {**{k: item[k].mean(dim=(1, 2)).tolist() for k in cams}, "task": item["task"]}
    return {"codebase_version": meta.info["codebase_version"], "frames": n, "episodes": meta.total_episodes,
            "fps": meta.fps, "cameras": cams, "tasks": {str(k): v for k, v in meta.tasks.items()},
            "episode_rows": {str(k): v for k, v in meta.episodes.items()},
            "columns": {k: table[k] for k in numeric},
            "episodes_stats": {str(e): _plain(s) for e, s in meta.episodes_stats.items()},
            "stats": _plain(meta.stats), "items": items}


def main() -> None:
    args = sys.argv[1:]
    samples = []
    if args[:1] == ["--samples"]:
        samples, args = [int(x) for x in args[1].split(",")], args[2:]
    print(json.dumps({"datasets": {root: report(root) for root in args},
                      "sample_indices": {str(n): sample_indices(n) for n in samples}}))


if __name__ == "__main__":
    main()
