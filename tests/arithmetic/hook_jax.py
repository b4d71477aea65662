"""A tiny JAX model shaped like openpi's, as a `chi0 merge --loss` hook for openpi JAX (orbax) checkpoints.

    x = (state − mean) / std          (the state's α-mixed norm stats, assets/aloha/norm_stats.json)
    h = x + tanh(x @ L)               (L: params/PaliGemma/llm/layers/mlp/linear, bf16)
    action ≈ h @ W + b                (W, b: params/action_in_proj/kernel, bias, fp32)

The loss is the mean squared error on the first action of each chunk, written in jax.numpy so that
`jax.grad` with respect to the mixing weights works (the gradient-descent strategies).
"""

from __future__ import annotations

import jax.numpy as jnp


def openpi_loss(params, batches, context):
    stats = context.norm_stats["aloha"]["state"]
    mean, std = jnp.asarray(stats["mean"], jnp.float32), jnp.asarray(stats["std"], jnp.float32)
    layer = params["PaliGemma"]["llm"]["layers"]["mlp"]["linear"].astype(jnp.float32)
    proj = params["action_in_proj"]
    total = 0.0
    for batch, key in zip(batches, context.keys):
        assert key is not None  # a fixed jax.random key per batch is handed over
        x = (jnp.asarray(batch["observation.state"]) - mean) / std
        h = x + jnp.tanh(x @ layer)
        pred = h @ proj["kernel"] + proj["bias"]
        total = total + jnp.mean((pred - jnp.asarray(batch["action"])[:, 0]) ** 2)
    return total / len(batches)


def float_loss(params, batches, context):
    """The same loss as a plain float: fine for inverse_loss / greedy, not for gradient descent."""
    return float(openpi_loss(params, batches, context))
