import importlib.util
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def load_script(relative: str):
    """A benchmark or recipe script (not a package module) loaded as a module, by its path under the root."""
    path = ROOT / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def atari_frames():
    """Random-play frames made with ale-py: Montezuma (train / held out) and Breakout."""
    from torchrl_adventurer.validation import random_play_frames

    montezuma = random_play_frames("montezuma", 3000, seed=0)
    other = random_play_frames("breakout", 1000, seed=1)
    return {"train": montezuma[:2000], "heldout": montezuma[2000:], "other": other}


@pytest.fixture(scope="session")
def gravitar_frames():
    """1,000 random-play Gravitar frames. With seed 2 both halves hold both of the
    screens random play reaches (the solar-system overview, frames 0-200 and
    900-1000, and a planet's surface in between), so a held-out half shows
    nothing the other half lacks; with seed 1 the first 500 frames are all
    overview and the second half mostly planet."""
    from torchrl_adventurer.validation import random_play_frames

    return random_play_frames("gravitar", 1000, seed=2)
