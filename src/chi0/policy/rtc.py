"""Real-Time Chunking (Black et al. 2025): the soft prefix mask and the guidance weight.

The policy's sampler (`FlowMatchingPolicy.sample`) uses these in π0's time convention
(t = 1 is noise, t = 0 is data). The paper writes τ = 1 − t; the formulas below are theirs:

- prefix mask W over the H positions of the new chunk, with P = H − s the length of the
  frozen prefix (the not-yet-executed part of the previous chunk) and d the delay:
  W_i = 1 for i < d; for d ≤ i < P a schedule decaying from 1 towards 0
  ("exp": c_i (e^{c_i} − 1)/(e − 1), "linear": c_i, with c_i = (P − i)/(P − d + 1);
  "ones": 1; "zeros": 0); W_i = 0 for i ≥ P.
- guidance weight min(β, (1 − τ)/(τ r²)) with r² = (1 − τ)² / (τ² + (1 − τ)²).
"""

from __future__ import annotations

import math

import torch

from chi0.policy.config import MASK_SCHEDULES


def prefix_weights(horizon: int, prefix_len: int, delay: int, schedule: str = "exp") -> torch.Tensor:
    """Soft prefix mask `[horizon]` (float32) for a prefix of `prefix_len` actions and delay `delay`."""
    if schedule not in MASK_SCHEDULES:
        raise ValueError(f"rtc schedule: expected one of {MASK_SCHEDULES}, got {schedule!r}")
    p = max(0, min(prefix_len, horizon))
    d = max(0, min(delay, p))
    w = torch.zeros(horizon, dtype=torch.float32)
    w[:d] = 1.0
    if p > d:
        i = torch.arange(d, p, dtype=torch.float32)
        c = (p - i) / (p - d + 1)
        if schedule == "exp":
            w[d:p] = c * (torch.exp(c) - 1.0) / (math.e - 1.0)
        elif schedule == "linear":
            w[d:p] = c
        elif schedule == "ones":
            w[d:p] = 1.0
        # "zeros": only the hard prefix of d actions
    return w


def guidance_weight(t: float, max_guidance: float) -> float:
    """Clipped guidance weight at π0 time t (τ = 1 − t), infinite at both ends -> clipped to β."""
    tau = 1.0 - t
    if tau <= 1e-6 or tau >= 1.0 - 1e-6:
        return float(max_guidance)
    r2 = (1.0 - tau) ** 2 / (tau**2 + (1.0 - tau) ** 2)
    return float(min(max_guidance, (1.0 - tau) / (tau * r2)))
