"""Novelty estimators behind one protocol: ``score(obs)``, ``loss(obs)``, ``make_estimator(name, shape)``.

Registered names: ``bigan``, ``bigan_lg``, ``bigan_ld``, ``rnd``, ``vae``, ``gaex``.
"""

from .base import NonFiniteUpdate, NoveltyEstimator, NoveltyTrainer, RunningObsNorm, estimator_names, make_estimator, register_estimator
from .bigan import BiGANNovelty
from .gaex import GAEXNovelty
from .rnd import RNDNovelty
from .vae import VAENovelty

__all__ = [
    "BiGANNovelty",
    "GAEXNovelty",
    "NonFiniteUpdate",
    "NoveltyEstimator",
    "NoveltyTrainer",
    "RNDNovelty",
    "RunningObsNorm",
    "VAENovelty",
    "estimator_names",
    "make_estimator",
    "register_estimator",
]
