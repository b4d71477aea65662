"""Trainer tests run single-threaded: the CI box has 2 cores shared by many test processes."""

from __future__ import annotations

import torch

torch.set_num_threads(1)
