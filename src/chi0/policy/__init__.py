"""Policies: the `Policy` protocol, the built-in flow-matching chunk policy, adapters."""

from chi0.policy.protocol import Indicator, Observation, Policy, PolicyMetadata

__all__ = ["Indicator", "Observation", "Policy", "PolicyMetadata"]
