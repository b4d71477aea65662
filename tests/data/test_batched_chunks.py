"""`ChunkDataset.get_batch` / `BatchedChunks`: a whole batch in one gather equals torch's collate of the items."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from chi0.data import BatchedChunks, ChunkDataset, EpisodeIndexError, collate_batch


@pytest.mark.parametrize("n_obs", [1, 3])
def test_a_batch_gathered_whole_equals_the_collated_items(synthetic, n_obs):
    cd = ChunkDataset(synthetic, chunk_length=6, n_obs_steps=n_obs, camera_keys=[])
    ks = [0, 1, len(cd) - 1, 5, 7, 2, len(cd) // 2]  # episode starts and ends: clamped and padded rows
    items = torch.utils.data.default_collate([cd[k] for k in ks])
    whole = cd.get_batch(ks)
    assert whole.keys() == items.keys()
    for key, value in items.items():
        if isinstance(value, torch.Tensor):
            assert whole[key].dtype == value.dtype and torch.equal(whole[key], value), key
        else:
            assert list(whole[key]) == list(value), key
    assert whole["action_is_pad"].any()  # the case that matters was exercised


def test_a_loader_over_batched_chunks_gives_the_same_batches(synthetic):
    cd = ChunkDataset(synthetic, chunk_length=4, camera_keys=[])
    per_item = list(torch.utils.data.DataLoader(cd, batch_size=5, shuffle=True,
                                                generator=torch.Generator().manual_seed(3)))
    whole = list(torch.utils.data.DataLoader(BatchedChunks(cd), batch_size=5, shuffle=True, collate_fn=collate_batch,
                                             generator=torch.Generator().manual_seed(3)))
    assert len(per_item) == len(whole)
    for a, b in zip(per_item, whole):
        np.testing.assert_array_equal(a["action"].numpy(), b["action"].numpy())
        assert list(a["task"]) == list(b["task"])


def test_cameras_fall_back_to_items_and_bad_indices_are_named(synthetic):
    cd = ChunkDataset(synthetic, chunk_length=4)  # with its cameras: decoding dominates, items are returned
    assert isinstance(cd.get_batch([0, 1]), list)
    plain = ChunkDataset(synthetic, chunk_length=4, camera_keys=[])
    with pytest.raises(EpisodeIndexError, match="out of range"):
        plain.get_batch([0, len(plain)])
