"""Configuration of the built-in flow-matching chunk policy.

Everything needed to rebuild the network lives here, so a checkpoint's `config.json`
alone (plus its weights and stats) reproduces the model; nothing is read from the
dataset at load time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from chi0.utils.config import from_dict

POLICY_TYPE = "flow_matching"

NORM_MODES = ("mean_std", "quantile", "min_max", "identity")
MASK_SCHEDULES = ("exp", "linear", "ones", "zeros")
EXPERTS = ("transformer", "mlp")
AUTO_PATCH = 5  # the most actions per token `action_patch=0` picks

# Architecture fields a checkpoint written before they existed lacks: it was built with these values, whatever
# today's defaults are, so old checkpoints keep loading as the model they were.
LEGACY_ARCHITECTURE: dict[str, Any] = {"expert": "transformer", "action_patch": 1, "input_skip": False}


@dataclass(frozen=True)
class PolicyConfig:
    """Sizes and switches of `FlowMatchingPolicy`; the defaults train on a laptop CPU in minutes.

    `state_dim`, `action_dim`, `env_state_dim` and `cameras` describe the data and are
    normally filled in by `chi0.train.train_policy` from the dataset's features.
    """

    # data layout
    state_dim: int = 14
    action_dim: int = 14
    env_state_dim: int = 0  # 0: the model does not use observation.environment_state
    cameras: list[str] = field(default_factory=list)  # full keys, e.g. "observation.images.top"
    image_shape: list[int] = field(default_factory=list)  # [3, H, W] every camera is resized to in training
    chunk_length: int = 50
    control_rate_hz: float = 50.0

    # actions and normalisation
    action_mode: str = "absolute"  # "absolute" | "delta" (action minus current state on delta_mask dims)
    delta_mask: list[bool] | None = None  # None with action_mode="delta": every dim is delta
    norm_mode: str = "mean_std"  # "mean_std" | "quantile" (q01/q99 -> [-1, 1]) | "min_max" | "identity"
    norm_min_scale: float = 1e-2  # floor on std / half-range: near-constant dims (a resting object's
    # quaternion) must not turn small deviations at test time into huge inputs

    # network
    dim: int = 64
    depth: int = 2
    heads: int = 4
    mlp_ratio: float = 2.0
    dropout: float = 0.0
    image_encoder: str = "cnn"  # "cnn" (small per-camera CNN) | "backbone" (pretrained, see backbone.py)
    cnn_channels: list[int] = field(default_factory=lambda: [16, 32, 64, 64])
    backbone_path: str | None = None  # folder with config.json + model.safetensors (used when building)
    backbone_config: dict[str, Any] | None = None  # architecture recorded in the checkpoint
    freeze_backbone: bool = True
    context_to_actions: bool = False  # also add a projection of all observation tokens to every action token
    # action expert: "transformer" (attention over action tokens) | "mlp" (one MLP over the whole flattened chunk,
    # the cheap head that matches transformers on state-based tasks; see docs/policy.md)
    expert: str = "transformer"
    # transformer: consecutive actions per token; 0 = auto, the largest divisor of chunk_length up to 5
    # (50 actions -> 10 tokens of 5, a step ~4x cheaper than one token per action)
    action_patch: int = 0
    # the expert outputs a gate g and a term o, velocity = o + g * x_t: at high flow time the velocity is mostly
    # the input noise, which a token narrower than its actions (action_patch * action_dim > dim) cannot pass on
    input_skip: bool = True
    mlp_width: int = 256  # mlp expert: hidden width
    mlp_depth: int = 2  # mlp expert: residual blocks
    task_buckets: int = 32  # task strings hash into this many embeddings (stable across datasets/subsets)
    tasks: list[str] = field(default_factory=list)  # tasks seen in training (informational)

    # flow matching (π0 convention: t=1 is noise, t=0 is data; velocity = noise - action)
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_min: float = 0.001
    time_max: float = 1.0
    num_steps: int = 10

    # advantage conditioning (Stage Advantage)
    advantage_conditioned: bool = False
    indicator_dropout: float = 0.3  # probability an indicator is replaced by "none" in training (CFG)

    # real-time chunking
    train_rtc_max_delay: int = 0  # >0: training-time RTC, prefix of d ~ U{0..max} clean actions
    rtc_schedule: str = "exp"
    rtc_max_guidance: float = 5.0

    def __post_init__(self) -> None:  # a PolicyConfig that exists is a valid one (chi0.utils.config)
        if self.action_mode not in ("absolute", "delta"):
            raise ValueError(f"policy.action_mode: expected 'absolute' or 'delta', got {self.action_mode!r}")
        if self.norm_mode not in NORM_MODES:
            raise ValueError(f"policy.norm_mode: expected one of {NORM_MODES}, got {self.norm_mode!r}")
        if self.rtc_schedule not in MASK_SCHEDULES:
            raise ValueError(f"policy.rtc_schedule: expected one of {MASK_SCHEDULES}, got {self.rtc_schedule!r}")
        if self.image_encoder not in ("cnn", "backbone"):
            raise ValueError(f"policy.image_encoder: expected 'cnn' or 'backbone', got {self.image_encoder!r}")
        if self.expert not in EXPERTS:
            raise ValueError(f"policy.expert: expected one of {EXPERTS}, got {self.expert!r}")
        if self.action_patch < 0 or (self.action_patch and self.chunk_length % self.action_patch):
            raise ValueError(f"policy.action_patch ({self.action_patch}) must be 0 (auto) or divide chunk_length "
                             f"({self.chunk_length})")
        if self.mlp_width < 1 or self.mlp_depth < 1:
            raise ValueError(f"policy.mlp_width and mlp_depth must be >= 1, got {self.mlp_width}, {self.mlp_depth}")
        if self.dim % self.heads:
            raise ValueError(f"policy.dim ({self.dim}) must be divisible by policy.heads ({self.heads})")
        if self.delta_mask is not None and len(self.delta_mask) != self.action_dim:
            raise ValueError(f"policy.delta_mask has {len(self.delta_mask)} entries, expected action_dim="
                             f"{self.action_dim}")
        if self.action_mode == "delta" and self.state_dim < self.action_dim:
            raise ValueError(f"policy.action_mode='delta' needs state_dim >= action_dim, got "
                             f"{self.state_dim} < {self.action_dim}")
        if self.cameras and len(self.image_shape) != 3:
            raise ValueError(f"policy.image_shape: expected [3, H, W] for cameras {self.cameras}, "
                             f"got {self.image_shape}")
        if not 0.0 < self.time_min < self.time_max <= 1.0:
            raise ValueError(f"policy.time_min/time_max: expected 0 < min < max <= 1, got "
                             f"{self.time_min}, {self.time_max}")
        if self.train_rtc_max_delay >= self.chunk_length:
            raise ValueError(f"policy.train_rtc_max_delay ({self.train_rtc_max_delay}) must be < chunk_length "
                             f"({self.chunk_length})")

    @property
    def patch(self) -> int:
        """Actions per transformer token: `action_patch`, or for 0 the largest divisor of chunk_length <= 5."""
        if self.action_patch:
            return self.action_patch
        return max(d for d in range(1, AUTO_PATCH + 1) if self.chunk_length % d == 0)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> PolicyConfig:
        return from_dict(cls, d, defaults=LEGACY_ARCHITECTURE)
