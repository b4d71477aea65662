"""Recognise the checkpoint formats users bring to a merge and list their tensor files.

Three layouts are understood, and a merge keeps the layout of its inputs:

- **chi0** — `config.json` with `"chi0_checkpoint"`, `model.safetensors` (or shards with
  `model.safetensors.index.json`) and `stats.safetensors` (normalisation statistics).
- **lerobot** — a LeRobot policy folder: `config.json` with `"type"`, `model.safetensors`,
  and processor state files (`policy_preprocessor*.safetensors`,
  `policy_postprocessor*.safetensors`) holding the normalisation statistics.
- **safetensors** — a plain PyTorch state dict: a `.safetensors` file, or a folder with
  `model.safetensors` or a sharded index, as openpi's PyTorch port writes them.

Weight tensors are merged with the chosen method; statistics files are always mixed
linearly with the same α; every other top-level file is copied from the first candidate, except
a chi0 candidate's training provenance (log, loss curve, train result): a merge was not trained,
so it writes its own provenance (`merge_result.json`) instead.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from chi0.arithmetic.safetensors_io import SafetensorsFile
from chi0.policy.folder import (
    CHECKPOINT_TAG,
    CONFIG_FILE,
    MODEL_FILE,
    MODEL_INDEX_FILE,
    STATS_FILE,
    TRAINING_FILES,
)

COPIED_DIRS = ("assets",)  # openpi keeps norm stats / assets here; copied from the first candidate


@dataclass
class Checkpoint:
    """A checkpoint on disk: which files hold weights, which hold statistics."""

    path: Path  # the folder, or the file for a bare state dict
    format: str  # "chi0" | "lerobot" | "safetensors"
    root: Path  # folder the relative names below are in
    weight_files: list[str]
    index: dict | None = None  # parsed model.safetensors.index.json, if sharded
    stats_files: list[str] = field(default_factory=list)
    single_file: bool = False
    _opened: dict[str, SafetensorsFile] = field(default_factory=dict, repr=False)

    def file(self, name: str) -> SafetensorsFile:
        """The opened safetensors file `name` (relative to `root`), opened once."""
        if name not in self._opened:
            self._opened[name] = SafetensorsFile(self.root / name)
        return self._opened[name]

    def weight_map(self) -> dict[str, str]:
        """Tensor name -> weight file holding it, in file order then data order."""
        mapping: dict[str, str] = {}
        for name in self.weight_files:
            f = self.file(name)
            for key, _info in sorted(f.tensors.items(), key=lambda kv: kv[1].begin):
                if key in mapping:
                    raise ValueError(f"{self.root / name}: tensor {key!r} also in {self.root / mapping[key]}")
                mapping[key] = name
        if self.index is not None:
            declared = self.index.get("weight_map", {})
            for key, fname in declared.items():
                if mapping.get(key) != fname:
                    raise ValueError(f"{self.root / MODEL_INDEX_FILE}: tensor {key!r} is listed in {fname} "
                                     f"but found in {mapping.get(key)}")
            extra = set(mapping) - set(declared)
            if extra:
                raise ValueError(f"{self.root / MODEL_INDEX_FILE}: tensor {sorted(extra)[0]!r} is in "
                                 f"{self.root / mapping[sorted(extra)[0]]} but not in the index")
        return mapping

    def copied_files(self) -> list[str]:
        """Top-level files (and `assets/`) that are copied, not merged, into the output."""
        if self.single_file:
            return []
        not_copied = set(self.weight_files) | set(self.stats_files) | {MODEL_INDEX_FILE}
        if self.format == "chi0":
            not_copied |= set(TRAINING_FILES)  # a merge writes its own provenance instead
        names = []
        for p in sorted(self.root.iterdir()):
            if p.name.startswith(".tmp-") or p.name in not_copied:
                continue
            if p.is_file() or (p.is_dir() and p.name in COPIED_DIRS):
                names.append(p.name)
        return names

    def close(self) -> None:
        for f in self._opened.values():
            f.close()
        self._opened.clear()


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def _weight_files(root: Path) -> tuple[list[str], dict | None]:
    index_path = root / MODEL_INDEX_FILE
    if index_path.is_file():
        index = _read_json(index_path)
        if "weight_map" not in index:
            raise ValueError(f"{index_path}: no 'weight_map' field")
        files = list(dict.fromkeys(index["weight_map"].values()))
        for name in files:
            if not (root / name).is_file():
                raise FileNotFoundError(f"{root / name}: shard listed in {index_path} not found")
        return files, index
    if (root / MODEL_FILE).is_file():
        return [MODEL_FILE], None
    raise FileNotFoundError(f"{root}: no {MODEL_FILE} or {MODEL_INDEX_FILE}")


def _lerobot_stats_files(root: Path) -> list[str]:
    names: list[str] = []
    for proc in sorted(root.glob("policy_*processor*.json")):
        for step in _read_json(proc).get("steps", []):
            state = step.get("state_file")
            if state and (root / state).is_file() and state not in names:
                names.append(state)
    for p in sorted(root.glob("policy_*processor*.safetensors")):
        if p.name not in names:
            names.append(p.name)
    return names


def open_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Recognise the checkpoint at `path` (a folder or a `.safetensors` file)."""
    path = Path(path)
    if path.is_file():
        if path.suffix != ".safetensors":
            raise ValueError(f"{path}: expected a checkpoint folder or a .safetensors file")
        return Checkpoint(path=path, format="safetensors", root=path.parent, weight_files=[path.name],
                          single_file=True)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    weights, index = _weight_files(path)
    config_path = path / CONFIG_FILE
    config = _read_json(config_path) if config_path.is_file() else {}
    if config.get(CHECKPOINT_TAG):
        stats = [STATS_FILE] if (path / STATS_FILE).is_file() else []
        return Checkpoint(path=path, format="chi0", root=path, weight_files=weights, index=index,
                          stats_files=stats)
    lerobot_stats = _lerobot_stats_files(path)
    if "type" in config or lerobot_stats:
        return Checkpoint(path=path, format="lerobot", root=path, weight_files=weights, index=index,
                          stats_files=lerobot_stats)
    return Checkpoint(path=path, format="safetensors", root=path, weight_files=weights, index=index)
