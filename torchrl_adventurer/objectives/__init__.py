"""Losses and advantage modules."""

from .dual_gae import DualGAE, dual_gae

__all__ = ["DualGAE", "dual_gae"]
