"""Which advantage indicator a run conditions on, and saying so.

A policy trained with advantage conditioning (Stage Advantage) is deployed conditioned on "positive", as
the paper does; running it with no indicator silently falls back to its unconditioned mode. So the
default follows the checkpoint: `positive` when its metadata says `advantage_conditioned`, otherwise
none. `--indicator none` asks for the unconditioned mode explicitly. Every run states the choice.
"""

from __future__ import annotations

from typing import Any

INDICATOR_CHOICES = ("positive", "negative", "none")


def is_advantage_conditioned(policy: Any) -> bool:
    meta = getattr(policy, "metadata", None)
    extra = getattr(meta, "extra", None) or {}
    return bool(extra.get("advantage_conditioned"))


def resolve_indicator(policy: Any, requested: str | None) -> tuple[str | None, str]:
    """`(indicator to pass to predict_chunk, one-line explanation)` for `requested` in
    positive | negative | none | None (None: the checkpoint's default)."""
    if requested is not None and requested not in INDICATOR_CHOICES:
        raise ValueError(f"--indicator: expected one of {', '.join(INDICATOR_CHOICES)}, got {requested!r}")
    conditioned = is_advantage_conditioned(policy)
    if requested is None:
        if conditioned:
            return "positive", ("advantage indicator: positive (the checkpoint is advantage-conditioned; "
                                "--indicator negative|none to change)")
        return None, "advantage indicator: none (the checkpoint is not advantage-conditioned)"
    if requested == "none":
        return None, "advantage indicator: none (unconditioned" + (
            ", although the checkpoint is advantage-conditioned)" if conditioned else ")")
    note = "" if conditioned else " (ignored by this checkpoint: it is not advantage-conditioned)"
    return requested, f"advantage indicator: {requested}{note}"


def check_cfg_scale(spec: str, cfg_scale: float | None) -> None:
    """Classifier-free guidance is a sampling option of a checkpoint; a ws:// server samples with its own."""
    if cfg_scale is None:
        return
    if spec.startswith(("ws://", "wss://")):
        raise ValueError(f"--cfg-scale: {spec} samples on the server; start it with `chi0 serve --cfg-scale "
                         f"{cfg_scale:g}` instead")
    if not cfg_scale == cfg_scale or cfg_scale < 0:
        raise ValueError(f"--cfg-scale: expected a weight >= 0, got {cfg_scale}")
