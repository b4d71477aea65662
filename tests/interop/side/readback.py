"""Open datasets with LeRobot 0.4.4 itself and report what it returns.

    python readback.py DATASET [DATASET ...]

Per dataset: `LeRobotDataset(root=...)` (its own metadata, parquet and video decoding checks run), the
frame/episode counts, tasks, features, and for the first, a middle and the last frame every numeric column
and the per-channel mean of every camera image (0..1, CHW as LeRobot returns it); and one item with
`delta_timestamps` for an action chunk. Prints one JSON line {dataset: report}.
"""

import json
import sys

import _shim  # noqa: F401  (must come first)
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def _value(v):
    if isinstance(v, torch.Tensor):
        return v.detach().to(torch.float64).reshape(-1).tolist()
    return v


def report(root: str) -> dict:
    ds = LeRobotDataset("chi0/readback", root=root)
    n = len(ds)
    cams = list(ds.meta.camera_keys)
    items = {}
    for g in sorted({0, n // 2, n - 1}):
        item = ds[g]
        row = {}
        for k, v in item.items():
            if k in cams:
                row[k] = {"shape": list(v.shape), "channel_mean": v.mean(dim=(1, 2)).tolist()}
            elif isinstance(v, torch.Tensor):
                row[k] = _value(v)
            elif k == "task":
                row[k] = v
        items[str(g)] = row
    fps = ds.meta.fps
    chunked = LeRobotDataset("chi0/readback", root=root, delta_timestamps={"action": [i / fps for i in range(5)]})
    c = chunked[n - 1]
    return {"frames": n, "episodes": ds.meta.total_episodes, "fps": fps, "cameras": cams,
            "tasks": list(ds.meta.tasks.index), "features": sorted(ds.meta.features),
            "items": items, "last_chunk": {"action": c["action"].tolist(), "action_is_pad": c["action_is_pad"].tolist()}}


def main() -> None:
    print(json.dumps({root: report(root) for root in sys.argv[1:]}))


if __name__ == "__main__":
    main()
