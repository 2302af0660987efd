"""Issue 2, item 8: BiGAN novelty on real Montezuma frames with default settings."""

import pytest
import torch

from torchrl_adventurer.novelty import BiGANNovelty, NoveltyTrainer, make_estimator
from torchrl_adventurer.novelty.base import cpu_computes_bfloat16
from torchrl_adventurer.validation import auroc

STEPS, BATCH = 200, 64


def _fit(data: torch.Tensor, steps: int = STEPS, **trainer_kwargs) -> BiGANNovelty:
    est = BiGANNovelty((1, 84, 84))
    NoveltyTrainer(est, **trainer_kwargs).fit(
        data, steps=steps, batch_size=BATCH, generator=torch.Generator().manual_seed(0)
    )
    return est.eval()


@pytest.fixture(scope="module")
def montezuma_bigan(atari_frames):
    """A BiGAN fitted to the Montezuma training frames, shared by the tests that only score."""
    torch.manual_seed(0)  # the autouse seed fixture runs after module-scoped fixtures
    return _fit(atari_frames["train"])


def test_montezuma_trained_bigan_finds_mirrored_and_other_game_novel(atari_frames, montezuma_bigan):
    est = montezuma_bigan
    heldout = atari_frames["heldout"]
    familiar = est.score(heldout)
    assert auroc(familiar, est.score(heldout.flip(-1))) >= 0.9
    assert auroc(familiar, est.score(atari_frames["other"])) >= 0.9


@pytest.mark.skipif(
    cpu_computes_bfloat16() is False,
    reason="this CPU emulates bfloat16 (7x float32's time: 3 min for this test); the bfloat16 step itself is "
    "held to float32's in test_formulas.py on every CPU",
)
def test_joint_bfloat16_steps_find_mirrored_and_other_game_novel_too(atari_frames):
    """The fast settings together, NoveltyTrainer(joint_step=True, compute_dtype=bfloat16): D's and E/G's steps
    from one forward pass, under autocast. The same property as the alternating float32 default's, at the same
    budget (scored in float32); AUROC 1.0 on both sets for init seeds 0-2. Each setting's step alone is held to
    its definition in test_formulas.py (the joint step's gradients, the bfloat16 step against float32's)."""
    est = _fit(atari_frames["train"], joint_step=True, compute_dtype=torch.bfloat16)
    heldout = atari_frames["heldout"]
    familiar = est.score(heldout)
    assert auroc(familiar, est.score(heldout.flip(-1))) >= 0.9
    assert auroc(familiar, est.score(atari_frames["other"])) >= 0.9


def test_discriminator_feature_term_alone_separates_frames(atari_frames, montezuma_bigan):
    """Eq. 4's (1 - alpha) L_D term on its own (bigan_ld, the fitted weights): it must
    separate as well as the full score, or the frame tests above pass without it.
    Measured 1.000 against mirrored frames and against Breakout (seed 0, 200 steps;
    L_G alone also 1.000). With the term dropped from the score bigan_ld scores 0
    everywhere (AUROC 0.5)."""
    ld = make_estimator("bigan_ld", (1, 84, 84))
    ld.load_state_dict(montezuma_bigan.state_dict())
    heldout = atari_frames["heldout"]
    familiar = ld.score(heldout)
    assert auroc(familiar, ld.score(heldout.flip(-1))) >= 0.95
    assert auroc(familiar, ld.score(atari_frames["other"])) >= 0.95


def test_another_game_becomes_less_novel_once_trained_on(atari_frames, gravitar_frames):
    # Gravitar is the hard case: sparse moving sprites on black and two screens
    # (see the fixture) leave more pixels to reconstruct than Montezuma's rooms.
    # AUROC 0.98 before the slower discriminator and the EMA scoring copy,
    # 0.78 with them, 0.64 with the squared term in the cycle-consistency loss;
    # issue 12's target is 0.75. Measured over init seeds 0-2: 0.63, 0.66, 0.70
    # at 500 steps (0.69, 0.72, 0.82 at 350), and 1.0 against the mirror in each.
    half = gravitar_frames.shape[0] // 2
    est = _fit(torch.cat([atari_frames["train"][:half], gravitar_frames[:half]]), steps=500)
    heldout = atari_frames["heldout"]
    a = auroc(est.score(heldout), est.score(gravitar_frames[half:]))
    assert a <= 0.75, a
    # and, trained on two games, it still tells Montezuma from its mirror image
    assert auroc(est.score(heldout), est.score(heldout.flip(-1))) >= 0.9


def test_an_update_makes_the_states_it_trained_on_more_familiar(atari_frames):
    # NoveltyTrainer.update is the recipe's schedule (16 steps of 64 on 1,024
    # states). Each update must lower the novelty of its own states, also once
    # the estimator has seen them before. With the discriminator at 2e-4 and no
    # EMA copy the drops were 4.28, -0.32, 0.15, -0.42; with them 4.41, 2.01, 0.99,
    # 0.42; now 4.86, 1.86, 0.78, 0.40. A squared cycle term alone (recon_loss='l2')
    # fails here: a negative drop on the 2nd or 3rd update for each of 4 init
    # seeds, e.g. 3.57, 0.39, -1.07, 0.28 (see the BiGANNovelty docstring).
    est = BiGANNovelty((1, 84, 84))
    trainer = NoveltyTrainer(est)
    gen = torch.Generator().manual_seed(0)
    chunks = atari_frames["train"].split(1000)
    drops = [trainer.update(c, generator=gen)["familiarity_drop"] for c in (*chunks, *chunks)]
    assert min(drops) > 0, drops
