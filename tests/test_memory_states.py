"""``benchmarks/memory_states.py``: where the object is in the states of a resettable run's memory."""

import numpy as np
import pytest
import torch
from conftest import load_script


def _bench():
    return load_script("benchmarks/memory_states.py")


def test_summarise_by_hand():
    mod = _bench()
    starts = np.array([[1.0, 0.9, 0.17], [1.0, 0.9, 0.16]])
    positions = np.array([[1.0, 0.9, 0.16], [1.0, 0.9, 0.025], [1.1, 0.9, 0.12]])
    got = mod.summarise(positions, starts, drop=0.05)
    assert got["states"] == 3
    assert got["height"] == {"min": 0.025, "median": 0.12, "max": 0.16}
    assert got["fallen"] == 1  # only 0.025 lies more than 5 cm below the lowest start (0.16); 0.12 does not
    assert got["distance_to_nearest_start"]["median"] == pytest.approx(np.hypot(0.1, 0.04))
    assert got["distance_to_nearest_start"]["max"] == pytest.approx(0.135)
    with pytest.raises(ValueError, match="holds no state"):
        mod.summarise(np.zeros((0, 3)), starts, drop=0.05)


@pytest.mark.parametrize("env_name", ["fetch_pick_and_place", "hand_manipulate_block"])
def test_memory_states_restore_to_where_the_object_was(env_name, tmp_path):
    """States snapshotted along a random episode, kept as the premise keeps them (encoded in a
    checkpoint's memory), restore to the object positions the env showed when they were taken."""
    from torchrl_adventurer.envs.memory import NoveltyMemory
    from torchrl_adventurer.envs.robotics import make_robotics_gym
    from torchrl_adventurer.envs.snapshot import encode_state, encoded_size, snapshot

    mod = _bench()
    env = make_robotics_gym(env_name, seed=3)
    goal_dim = int(np.prod(env.unwrapped.observation_space["achieved_goal"].shape))
    memory, seen = NoveltyMemory(4), []
    obs, _ = env.reset(seed=3)
    for step in range(40):
        obs, *_ = env.step(env.action_space.sample())
        if step % 10 == 9:
            state = snapshot(env)
            memory.add(float(step), encode_state(state, torch.zeros(encoded_size(state), dtype=torch.uint8)))
            seen.append(obs[-goal_dim:][:3].astype(np.float64))
    env.close()
    torch.save({"parts": {"memory": memory.state_dict()}, "counters": {"frames": 40}}, tmp_path / "checkpoint.pt")
    frames, pairs = mod.memory_of(tmp_path / "checkpoint.pt")
    assert frames == 40 and sorted(b for b, _ in pairs) == [9.0, 19.0, 29.0, 39.0]
    positions = mod.object_positions(env_name, [st for _, st in sorted(pairs, key=lambda p: p[0])])
    np.testing.assert_allclose(positions, np.stack(seen), atol=1e-6)
    starts = mod.start_positions(env_name, 3)
    assert starts.shape == (3, 3) and np.all(starts[:, 2] > 0.1)  # on Fetch's table, in the hand's palm


def test_a_run_without_the_premise_names_it(tmp_path, capsys):
    mod = _bench()
    torch.save({"parts": {"actor": {}}, "counters": {"frames": 1}}, tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match="did not use the resettable premise"):
        mod.memory_of(tmp_path / "checkpoint.pt")
    run = tmp_path / "root" / "hand_manipulate_block" / "adventurer" / "seed0"
    run.mkdir(parents=True)
    (tmp_path / "checkpoint.pt").rename(run / "checkpoint.pt")
    with pytest.raises(SystemExit):
        mod.main(["--root", str(tmp_path / "root"), "--methods", "adventurer", "--starts", "1"])
    assert "has no novelty memory: the run did not use the resettable premise" in capsys.readouterr().err
