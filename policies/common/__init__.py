"""Shared math for every policy: backbones, flow helpers, checkpoint I/O."""

from policies.common.nets import ConditionalUnet1D, FiLMResidualMLP, build_backbone

__all__ = ["ConditionalUnet1D", "FiLMResidualMLP", "build_backbone"]
