"""benchmarks/familiarity.py's schedule option: ``--update`` reaches every estimator update, and bad keys
are refused by name (the protocol's numbers are the benchmark's, not the suite's)."""

import pytest
import torch
from conftest import load_script


def _data(batch: int, warm: int, mixed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)

    def frames(n):
        return torch.randint(0, 256, (n, 1, 84, 84), dtype=torch.uint8, generator=g)

    n_new = batch // 4
    return {
        "room1": frames(warm * batch + mixed * (batch - n_new)),
        "room0": frames(mixed * n_new),
        "heldout_room1": frames(8),
        "heldout_room0": frames(8),
    }


def test_the_update_schedule_sets_the_steps_of_every_update():
    fam = load_script("benchmarks/familiarity.py")
    data = _data(16, 1, 1)
    kw = dict(seed=0, warm=1, mixed=1, batch=16)
    default = fam.run("rnd", data, **kw)
    quarter = fam.run("rnd", data, update_kwargs=fam.parse_update(["epochs=1"]), **kw)
    assert default["steps_per_update"] == 16  # 4 epochs of a fresh 25 % in 4 minibatches
    assert quarter["steps_per_update"] == 4
    assert len(quarter["excess"]) == 2


@pytest.mark.parametrize("item", ["epochz=1", "epochs", "epochs=x"])
def test_a_bad_update_key_or_value_is_refused_by_name(item):
    fam = load_script("benchmarks/familiarity.py")
    with pytest.raises(SystemExit, match="--update"):
        fam.parse_update([item])
