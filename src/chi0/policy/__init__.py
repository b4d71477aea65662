"""Policies: the `Policy` protocol, the built-in flow-matching chunk policy, adapters."""

from chi0.policy.adapter import FlowPolicyAdapter, load_policy
from chi0.policy.backbone import ResNetBackbone, load_backbone, save_backbone
from chi0.policy.checkpoint import (
    load_checkpoint,
    load_state_dict,
    load_stats,
    read_checkpoint_config,
    save_checkpoint,
    save_stats,
)
from chi0.policy.config import PolicyConfig
from chi0.policy.folder import read_safetensors, write_safetensors
from chi0.policy.model import FlowMatchingPolicy
from chi0.policy.normalize import unit_stats
from chi0.policy.protocol import Indicator, Observation, Policy, PolicyMetadata
from chi0.policy.rtc import guidance_weight, prefix_weights

__all__ = [
    "FlowMatchingPolicy",
    "FlowPolicyAdapter",
    "Indicator",
    "Observation",
    "Policy",
    "PolicyConfig",
    "PolicyMetadata",
    "ResNetBackbone",
    "guidance_weight",
    "load_backbone",
    "load_checkpoint",
    "load_policy",
    "load_state_dict",
    "load_stats",
    "prefix_weights",
    "read_checkpoint_config",
    "read_safetensors",
    "save_backbone",
    "save_checkpoint",
    "save_stats",
    "unit_stats",
    "write_safetensors",
]
