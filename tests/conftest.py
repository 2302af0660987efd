import pytest
import torch


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def atari_frames():
    """Random-play frames made with ale-py: Montezuma (train / held out) and Breakout."""
    from torchrl_adventurer.evaluation import random_play_frames

    montezuma = random_play_frames("montezuma", 3000, seed=0)
    other = random_play_frames("breakout", 1000, seed=1)
    return {"train": montezuma[:2000], "heldout": montezuma[2000:], "other": other}
