"""Novelty estimators behind one protocol: ``score(obs)``, ``loss(obs)``, ``make_estimator(name, shape)``.

Registered names: ``bigan``, ``bigan_lg``, ``bigan_ld``, ``rnd``, ``vae``, ``gaex``; ensembles join them
with ``+`` (``bigan+rnd``). E3B's inverse-dynamics embedding (``InverseDynamicsEmbedding``) is the
episodic bonus's other embedding.
"""

from .base import (
    NonFiniteUpdate,
    NoveltyEstimator,
    NoveltyTrainer,
    RunningObsNorm,
    check_observations,
    estimator_names,
    is_estimator_name,
    make_estimator,
    register_estimator,
)
from .bigan import BiGANNovelty
from .ensemble import EnsembleNovelty
from .gaex import GAEXNovelty
from .inverse_dynamics import InverseDynamicsEmbedding, InverseDynamicsLoss
from .loss import NoveltyLoss
from .rnd import RNDNovelty
from .vae import VAENovelty

__all__ = [
    "BiGANNovelty",
    "EnsembleNovelty",
    "GAEXNovelty",
    "InverseDynamicsEmbedding",
    "InverseDynamicsLoss",
    "NonFiniteUpdate",
    "NoveltyLoss",
    "NoveltyEstimator",
    "NoveltyTrainer",
    "RNDNovelty",
    "RunningObsNorm",
    "VAENovelty",
    "check_observations",
    "estimator_names",
    "is_estimator_name",
    "make_estimator",
    "register_estimator",
]
