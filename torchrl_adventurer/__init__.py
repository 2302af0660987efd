"""torchrl-adventurer: novelty-driven exploration for TorchRL (Adventurer, Liu & Liu, arXiv 2503.18612).

Subpackages: ``novelty`` (estimators and trainer), ``envs`` (transforms, env
factories, snapshots, novelty memory), ``objectives`` (DualGAE),
``evaluation`` (validation protocols).
"""

__version__ = "0.1.0"
