"""LeRobot-format datasets: read v3.0/v2.1, write v3.0/v2.1, the chunked training dataset, episode tools.

    ds = open_dataset("path/to/lerobot_dataset")          # v3.0 or v2.1
    w = create_dataset("out", fps=50, features={...})      # v3.0 writer: add_frame / save_episode / finalize
                                                           # (codebase_version="v2.1": chi0.data.v21)
    train = ChunkDataset(ds, chunk_length=50)              # torch Dataset of (observation, action chunk)
"""

from chi0.data.chunk import BatchedChunks, ChunkDataset, collate_batch
from chi0.data.create import append_dataset, create_dataset
from chi0.data.dataset import Dataset, EpisodeIndexError, open_dataset
from chi0.data.stats import aggregate_stats, compute_stats
from chi0.data.tools import (
    copy_episodes,
    merge_datasets,
    select_episodes,
    split_dataset,
    with_columns,
    with_constant_columns,
)
from chi0.data.writer import DatasetWriter

__all__ = [
    "BatchedChunks",
    "ChunkDataset",
    "Dataset",
    "DatasetWriter",
    "EpisodeIndexError",
    "aggregate_stats",
    "append_dataset",
    "collate_batch",
    "compute_stats",
    "copy_episodes",
    "create_dataset",
    "merge_datasets",
    "open_dataset",
    "select_episodes",
    "split_dataset",
    "with_columns",
    "with_constant_columns",
]
