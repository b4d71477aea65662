"""Camera frames between their two forms: uint8 HWC on disk and on the wire, float CHW in models.

The training dataset (`chi0.data.ChunkDataset`) and the deployed policy (`chi0.policy`'s adapter)
must turn a frame into the same tensor, or the policy sees different inputs at deployment than
in training — so the conversion is written once, here, below both.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["image_to_tensor"]


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """uint8 `[H, W, C]` -> contiguous float32 `[C, H, W]` in [0, 1]; a float image keeps its values."""
    t = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float()
    return t.div_(255.0) if image.dtype == np.uint8 else t
