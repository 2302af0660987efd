"""torchrl-adventurer: novelty-driven exploration for TorchRL (Adventurer, Liu & Liu, arXiv 2503.18612).

Subpackages: ``novelty`` (estimators and trainer), ``envs`` (transforms, env
factories, snapshots, novelty memory), ``objectives`` (DualGAE, the PPO
update). Modules: ``models`` (actor, dual critic), ``collection`` (novelty
transform, worker envs, collector, warm-up, policy evaluation), ``metrics``
(exploration metrics), ``checkpoint``, ``config`` (the recipe's), ``validation``
(estimator validation protocols), ``maps`` and ``plotting``.
"""

__version__ = "0.1.0"


def load_recipe(name: str = "ppo_adventurer"):
    """``recipes/<name>.py`` of this checkout as a module (its ``main(argv)``),
    for the benchmarks and tests. The recipes are scripts beside the package
    and are not installed with it, so this needs a checkout (an editable install)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "recipes" / f"{name}.py"
    if not path.is_file():
        raise FileNotFoundError(f"no recipe {path}: the recipes come with a checkout of torchrl-adventurer (pip install -e .)")
    spec = importlib.util.spec_from_file_location(f"recipes.{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
