"""Losses, advantage modules and the PPO update."""

from .dual_gae import DualGAE, dual_gae
from .ppo import ppo_update

__all__ = ["DualGAE", "dual_gae", "ppo_update"]
