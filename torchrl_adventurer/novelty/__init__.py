"""Novelty estimators behind one protocol: ``score(obs)``, ``loss(obs)``, ``make_estimator(name, shape)``."""

from .base import NoveltyEstimator, NoveltyTrainer, RunningObsNorm, estimator_names, make_estimator, register_estimator
from .bigan import BiGANNovelty

__all__ = [
    "BiGANNovelty",
    "NoveltyEstimator",
    "NoveltyTrainer",
    "RunningObsNorm",
    "estimator_names",
    "make_estimator",
    "register_estimator",
]
