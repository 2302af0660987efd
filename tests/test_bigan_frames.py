"""Issue 2, item 8: BiGAN novelty on real Montezuma frames with default settings."""

import torch

from torchrl_adventurer.evaluation import auroc
from torchrl_adventurer.novelty import BiGANNovelty, NoveltyTrainer

STEPS, BATCH = 200, 64


def _fit(data: torch.Tensor) -> BiGANNovelty:
    est = BiGANNovelty((1, 84, 84))
    NoveltyTrainer(est).fit(data, steps=STEPS, batch_size=BATCH, generator=torch.Generator().manual_seed(0))
    return est.eval()


def test_montezuma_trained_bigan_finds_mirrored_and_other_game_novel(atari_frames):
    est = _fit(atari_frames["train"])
    heldout = atari_frames["heldout"]
    familiar = est.score(heldout)
    assert auroc(familiar, est.score(heldout.flip(-1))) >= 0.9
    assert auroc(familiar, est.score(atari_frames["other"])) >= 0.9


def test_other_game_stops_being_novel_once_trained_on(atari_frames):
    other = atari_frames["other"]
    mixed = torch.cat([atari_frames["train"][:500], other[:500]])
    est = _fit(mixed)
    assert auroc(est.score(atari_frames["heldout"]), est.score(other[500:])) <= 0.75
    # and it still tells Montezuma from its mirror image
    assert auroc(est.score(atari_frames["heldout"]), est.score(atari_frames["heldout"].flip(-1))) >= 0.9
