"""chi0: the χ0 (KAI0) recipe for robust dual-arm manipulation.

Layers (see DESIGN.md): data → policy → train → pillars (arithmetic, advantage,
deploy, dagger, eval) → recipe → cli, with sim beside them knowing no policy.
"""

__version__ = "0.1.0"
