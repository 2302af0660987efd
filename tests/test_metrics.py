"""Issue 12: exploration metrics that count places and events, checked by hand."""

import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_adventurer.envs.atari import make_atari_gym
from torchrl_adventurer.envs.factory import make_env
from torchrl_adventurer.metrics import CELL_BIN, ExplorationMetrics

DATA = Path(__file__).resolve().parent / "data"


def _replay(actions):
    env = make_env("montezuma", num_envs=1, sticky_prob=0.0, seed=0)
    td, rows = env.reset(), []
    for a in actions:
        td["action"] = torch.tensor(a)
        out = env.step(td)
        rows.append(out.clone())
        td = env.step_mdp(out)
    return torch.stack(rows).unsqueeze(0)  # [1 env, T]


def test_key_pickup_door_and_binned_cells_on_a_scripted_route():
    actions = json.loads((DATA / "montezuma_key_door.json").read_text())["actions"]
    batch = _replay(actions)
    assert float(batch["next", "episode_reward"][0, -1]) == 400.0  # key 100 + door 300
    metrics = ExplorationMetrics()
    # two batches, split mid-route: the counts carry over
    first = metrics(batch[:, :150])
    out = metrics(batch[:, 150:])
    assert first["train/key_pickups"] == 1.0 and first["train/doors_opened"] == 0.0
    assert out["train/key_pickups"] == 1.0 and out["train/doors_opened"] == 1.0
    ram = batch["next", "ram_cell"].reshape(-1, 4).tolist()
    by_hand = {(r, x // CELL_BIN, y // CELL_BIN) for r, x, y, _ in ram}
    assert out["train/binned_cells"] == len(by_hand) and out["train/cells_visited"] == len({tuple(c[:3]) for c in ram})
    assert out["train/binned_cells"] < out["train/cells_visited"] and out["train/rooms_visited"] == 1.0
    assert metrics.binned == Counter(
        (r, x // CELL_BIN, y // CELL_BIN) for r, x, y, _ in ram
    )  # steps per cell, both batches
    state = metrics.state_dict()
    again = ExplorationMetrics()
    again.load_state_dict(state)
    assert (again.key_pickups, again.doors_opened, again.binned) == (1, 1, metrics.binned)


def test_montezuma_lives_drop_on_the_step_the_last_life_is_taken():
    env = make_atari_gym("montezuma", sticky_prob=0.0, seed=0)
    env.ale.setRAM(58, 0)  # the last life
    rng = np.random.default_rng(0)
    lives, steps = [], 0
    while True:
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(18)))
        lives.append(int(obs["lives"][0]))
        steps += 1
        if terminated or truncated or steps > 3000:
            break
    assert terminated
    first_zero = lives.index(0)
    assert steps - 1 - first_zero == 13  # ALE's own count would drop only at the game over


def test_fetch_object_metrics_by_hand():
    # 2 envs x 3 steps; env 0's episode ends at step 1 having moved 3 cm, env 1's at step 2 having moved 1 cm
    pos = torch.tensor(
        [
            [[1.30, 0.70, 0.42], [1.33, 0.70, 0.42], [1.30, 0.70, 0.42]],
            [[1.20, 0.80, 0.42], [1.21, 0.80, 0.42], [1.21, 0.80, 0.42]],
        ]
    )
    disp = torch.tensor([[0.0, 0.03, 0.0], [0.0, 0.01, 0.01]])
    done = torch.tensor([[False, True, False], [False, False, True]]).unsqueeze(-1)
    nxt = {
        "object_position": pos,
        "object_displacement": disp,
        "done": done,
        "episode_reward": torch.zeros(2, 3, 1),
        "is_success": torch.zeros(2, 3),
    }
    out = ExplorationMetrics()(TensorDict({"next": nxt}, [2, 3]))
    assert out["train/object_moved_rate"] == 0.5
    cells = {tuple(c) for c in torch.div(pos.reshape(-1, 3), 0.02, rounding_mode="floor").long().tolist()}
    assert out["train/object_cells"] == len(cells)


def test_hand_turn_metrics_by_hand():
    # 2 envs x 2 steps; env 0's episode ends at step 1 having turned 100 degrees, env 1's at step 1 having turned 30
    rotation = torch.tensor([[0.5, 1.75], [0.1, 0.52]])
    turn = torch.tensor(  # Euler angles of the turn from the start: 30-degree cells (0, 0, 0), (3, 0, 0), (-1, 0, 0)
        [[[0.1, 0.0, 0.0], [1.7, 0.0, 0.0]], [[0.1, 0.1, 0.1], [-0.2, 0.0, 0.0]]]
    )
    nxt = {
        "object_turn": turn,
        "object_rotation": rotation,
        "done": torch.tensor([[False, True], [False, True]]).unsqueeze(-1),
        "episode_reward": torch.zeros(2, 2, 1),
    }
    metrics = ExplorationMetrics()
    out = metrics(TensorDict({"next": nxt}, [2, 2]))
    assert out["train/object_turned_rate"] == 0.5  # only env 0 passed a quarter turn
    assert out["train/turn_cells"] == 3
    again = ExplorationMetrics()
    again.load_state_dict(metrics.state_dict())  # the cells and their step counts survive a checkpoint
    assert again.turn_cells == metrics.turn_cells == {(0, 0, 0): 2, (3, 0, 0): 1, (-1, 0, 0): 1}


def test_hand_env_reports_the_blocks_turn_from_the_episode_start():
    from torchrl_adventurer.envs.robotics import rotation_angle

    env = make_env("hand_manipulate_block", num_envs=1)
    td = env.rollout(110, break_when_any_done=False)  # one 100-step episode and the start of the next
    rotation = td["next", "object_rotation"].reshape(-1)
    assert (rotation[1:100] >= rotation[:99]).all() and rotation[99] > 0  # a running maximum within the episode
    assert rotation[100] < rotation[99]  # counted afresh from the next episode's start
    # the turn's own angle is the block's angle from its start orientation, at most the running maximum
    quat = td["next", "observation"][..., -4:].reshape(-1, 4).double().numpy()  # achieved_goal's quaternion
    start = td["observation"].reshape(110, -1)[0, -4:].double().numpy()
    euler = td["next", "object_turn"].reshape(-1, 3)
    assert euler.shape == (110, 3) and torch.isfinite(euler).all()
    angles = torch.tensor([rotation_angle(q, start) for q in quat[:100]])
    assert torch.allclose(angles.cummax(0).values.float(), rotation[:100], atol=1e-5)
    assert "object_turn" not in make_env("fetch_pick_and_place", num_envs=1).reset()


def test_fetch_env_reports_displacement_from_the_episode_start():
    env = make_env("fetch_pick_and_place", num_envs=1)
    td = env.rollout(60)  # one 50-step episode and the start of the next
    disp = td["next", "object_displacement"].reshape(-1)
    assert (disp[1:50] >= disp[:49]).all()  # a running maximum within the episode
    assert torch.isfinite(td["next", "object_position"]).all() and td["next", "object_position"].shape[-1] == 3
