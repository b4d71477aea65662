"""Convert chi0-written v2.1 datasets to v3.0 with LeRobot 0.4.4's own converter, then open them in LeRobot.

    python convert_v21.py WORKDIR DATASET [DATASET ...]

Runs in the 0.4.4 side venv. Each DATASET is copied to WORKDIR/chi0/<name> (the converter moves folders
around its input) and converted there in place by `lerobot.datasets.v30.convert_dataset_v21_to_v30.
convert_dataset(..., push_to_hub=False)`; the result is opened with `LeRobotDataset` and its counts
reported. Prints one JSON line {dataset: {"converted": path, "frames", "episodes", "version"}}.
"""

import json
import shutil
import sys
from pathlib import Path

import _shim  # noqa: F401  (must come first)
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset


def convert(work: Path, src: Path) -> dict:
    root = work / "chi0" / src.name
    shutil.copytree(src, root, ignore=shutil.ignore_patterns("*.result.json"))
    convert_dataset(repo_id=f"chi0/{src.name}", root=str(work), push_to_hub=False)
    ds = LeRobotDataset(f"chi0/{src.name}", root=root)
    return {"converted": str(root), "frames": len(ds), "episodes": ds.meta.total_episodes,
            "version": ds.meta.info["codebase_version"]}


def main() -> None:
    work = Path(sys.argv[1])
    print(json.dumps({src: convert(work, Path(src)) for src in sys.argv[2:]}))


if __name__ == "__main__":
    main()
