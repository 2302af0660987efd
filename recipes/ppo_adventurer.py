"""PPO + Adventurer (Liu & Liu, arXiv 2503.18612, Algorithm 1) on the paper's tasks and MiniGrid.

    python recipes/ppo_adventurer.py env=montezuma novelty=bigan total_frames=65536 output_dir=runs/mz
    python recipes/ppo_adventurer.py env=multiroom novelty=bigan episodic=product   # with E3B's episodic bonus
    python recipes/ppo_adventurer.py novelty=rnd                                     # RND instead of the BiGAN
    python recipes/ppo_adventurer.py novelty=none                                    # plain PPO
    python recipes/ppo_adventurer.py --help    # every key, grouped, with its default and doc

Every config key (``torchrl_adventurer.config.PPOConfig``) can be set as key=value. The run
leaves ``config.json``, CSV metrics under ``csv/scalars``, ``checkpoint.pt`` (``resume=`` continues
from it) and its pictures (``curves.png``, and ``maps.png`` or ``coverage.png``) in ``output_dir``.

The algorithm is :class:`torchrl_adventurer.trainers.AdventurerTrainer`; per collected batch:

1. score the visited states' novelty B(s) (Eq. 4 for the BiGAN), optionally times an episodic bonus;
2. the intrinsic reward (Eq. 5, or RND's normaliser: ``intrinsic_norm=rnd``);
3. the two-stream advantage A = A_e + beta A_i (``DualGAE``);
4. PPO epochs (TorchRL's ``ClipPPOLoss``);
5. the estimator's update on the visited states;
6. with ``resettable=true``, episodes start from the previous batch's most novel states (Appendix A).
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl_adventurer.config import parse_cli


def main(argv: list[str] | None = None) -> Path:
    cfg = parse_cli(sys.argv[1:] if argv is None else argv)  # --help prints every key; a bad key exits with status 2
    # torch and TorchRL load only after the keys are checked: a bad key fails in 0.05 s
    from torchrl_adventurer.trainers import AdventurerTrainer

    trainer = AdventurerTrainer(cfg)  # env, models, estimator, normaliser, loss, GAE, optimisers, collector, logger
    return trainer.train()  # collect -> learn (Algorithm 1) -> log, checkpoint; the run's pictures at the end


if __name__ == "__main__":
    main()
