"""MiniGrid tasks: pixels, the symbolic view, fixed and procedural layouts, snapshots, TorchRL specs."""

import pickle

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_adventurer.envs.factory import make_env, make_single_env, task_spec
from torchrl_adventurer.envs.minigrid import MiniGridPixels, egocentric_image, make_minigrid_gym, symbolic_planes
from torchrl_adventurer.envs.snapshot import restore, snapshot


@pytest.mark.parametrize("task", ["multiroom", "doorkey16", "keycorridor_s3r3"])
def test_pixels_equal_minigrids_own_pov_render(task):
    env = make_minigrid_gym(task, tile=4)
    obs, _ = env.reset()
    rng = np.random.default_rng(0)
    u = env.unwrapped
    for _ in range(150):
        assert obs["pixels"].dtype == np.uint8 and obs["pixels"].shape == (3, 28, 28)
        assert np.array_equal(obs["pixels"].transpose(1, 2, 0), u.get_pov_render(4))
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(7)))
        if terminated or truncated:
            obs, _ = env.reset()


@pytest.mark.parametrize("task", ["multiroom", "doorkey8", "doorkey16", "keycorridor_s3r3", "obstructedmaze_1dl"])
def test_egocentric_image_equals_minigrids_own_view(task):
    """The fast view MiniGridPixels installs is MiniGrid's gen_obs image, cell for cell:
    on random walks over new layouts, carrying objects, with doors opened, and with
    see_through_walls."""
    from minigrid.minigrid_env import MiniGridEnv

    env = make_minigrid_gym(task, layout_seed=None, seed=0)
    env.reset()
    u = env.unwrapped
    assert "gen_obs" in vars(u)  # installed on the instance: the env's step and reset use it
    rng = np.random.default_rng(0)
    carried = opened = 0
    for t in range(2000):
        u.see_through_walls = t % 4 == 0
        assert np.array_equal(egocentric_image(u), MiniGridEnv.gen_obs(u)["image"]), f"step {t}"
        _, _, terminated, truncated, _ = env.step(int(rng.integers(7)))
        carried += u.carrying is not None
        opened += any(c is not None and c.type == "door" and c.is_open for c in u.grid.grid)
        if terminated or truncated:
            env.reset()
    # what these seeded walks reach (measured): between them, doors opened and objects carried
    reached = {
        "multiroom": (True, False),
        "doorkey8": (True, True),
        "doorkey16": (False, False),
        "keycorridor_s3r3": (True, False),
        "obstructedmaze_1dl": (False, True),
    }
    assert (opened > 0, carried > 0) == reached[task]
    again = pickle.loads(pickle.dumps(env)).unwrapped  # the env still pickles
    assert np.array_equal(again.gen_obs()["image"], MiniGridEnv.gen_obs(u)["image"])


@pytest.mark.parametrize("task", ["multiroom", "doorkey8", "keycorridor_s3r3"])
def test_the_symbolic_view_is_minigrids_encoding_one_hot_and_plays_as_the_pixels_env(task):
    """Each cell of MiniGridSymbolic's view has one object type, one colour and one state plane lit, and
    they decode to MiniGrid's own ``gen_obs`` image ([x, y] there, [y, x] here as in the pixels); on
    new layouts, the symbolic and the pixels env of one seed play the same episodes."""
    from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX
    from minigrid.minigrid_env import MiniGridEnv

    sym = make_minigrid_gym(task, obs="symbolic", layout_seed=None, seed=0, max_episode_steps=100)
    pix = make_minigrid_gym(task, layout_seed=None, seed=0, max_episode_steps=100)
    assert (sym.obs_key, pix.obs_key) == ("symbolic", "pixels")
    assert sym.observation_space["symbolic"].shape == (20, 7, 7)
    (s, _), (p, _) = sym.reset(seed=0), pix.reset(seed=0)
    bounds = np.cumsum([0, len(OBJECT_TO_IDX), len(COLOR_TO_IDX), 3])
    rng, episodes, doors = np.random.default_rng(0), 0, 0
    for _ in range(400):
        planes = s["symbolic"]
        assert planes.dtype == np.uint8 and set(np.unique(planes)) <= {0, 255}
        lit = [planes[a:b] > 0 for a, b in zip(bounds[:-1], bounds[1:])]
        assert all((group.sum(0) == 1).all() for group in lit)
        decoded = np.stack([group.argmax(0) for group in lit], -1)  # [y, x, field]
        assert np.array_equal(decoded.transpose(1, 0, 2), MiniGridEnv.gen_obs(sym.unwrapped)["image"])
        doors += int(lit[0][OBJECT_TO_IDX["door"]].any())
        assert np.array_equal(s["agent_cell"], p["agent_cell"])
        action = int(rng.integers(7))
        s, rs, ts, us, si = sym.step(action)
        p, rp, tp, up, pi = pix.step(action)
        assert (rs, ts, us, si["is_success"]) == (rp, tp, up, pi["is_success"])
        if ts or us:
            (s, _), (p, _), episodes = sym.reset(), pix.reset(), episodes + 1
    assert doors > 0  # the walks saw doors (their planes were checked)
    assert episodes >= 3  # on new layouts: 100-step episodes


def test_symbolic_planes_and_the_obs_option_refuse_what_they_cannot_encode():
    with pytest.raises(ValueError, match=r"\[x, y, 3\] encoding, got shape \(7, 7\)"):
        symbolic_planes(np.zeros((7, 7), np.uint8))
    bad = np.zeros((7, 7, 3), np.uint8)
    bad[0, 0, 1] = 6  # no seventh colour
    with pytest.raises(ValueError, match=r"must lie below \(11, 6, 3\)"):
        symbolic_planes(bad)
    with pytest.raises(ValueError, match="observed as one of pixels, symbolic"):
        make_minigrid_gym("multiroom", obs="rgb")
    with pytest.raises(ValueError, match="minigrid_obs=symbolic is a MiniGrid option"):
        task_spec("montezuma", minigrid_obs="symbolic")


def test_the_symbolic_view_holds_its_specs_on_single_serial_parallel_and_vector_envs():
    spec = task_spec("multiroom", minigrid_obs="symbolic")
    assert (spec.obs_key, spec.image) == ("symbolic", True)
    check_env_specs(make_single_env("multiroom", minigrid_obs="symbolic"))
    check_env_specs(make_env("multiroom", num_envs=2, minigrid_obs="symbolic"))
    vec = make_env("multiroom", num_envs=2, vector=True, minigrid_obs="symbolic")
    check_env_specs(vec)
    penv = ParallelEnv(2, lambda: make_single_env("multiroom", minigrid_obs="symbolic"))
    try:
        check_env_specs(penv)
    finally:
        penv.close()
    td = vec.rollout(50, break_when_any_done=False)
    assert td["symbolic"].shape == (2, 50, 20, 7, 7) and "pixels" not in td.keys()


def test_an_env_that_makes_its_own_view_keeps_it():
    from minigrid.envs import EmptyEnv

    class Blind(EmptyEnv):
        def gen_obs(self):
            obs = super().gen_obs()
            return {**obs, "image": np.zeros_like(obs["image"])}

    env = MiniGridPixels(Blind(size=5))
    obs, _ = env.reset()
    assert "gen_obs" not in vars(env.unwrapped) and not obs["pixels"].any()
    with pytest.raises(ValueError, match="expected below 16"):
        env._obs(np.full((7, 7, 3), 16, np.uint8))


def _layout(env):
    return env.unwrapped.grid.encode().tobytes(), tuple(int(v) for v in env.unwrapped.agent_pos)


def test_fixed_layout_repeats_and_procedural_layouts_differ():
    def layouts(env, n):
        out = []
        for _ in range(n):
            env.reset()
            out.append(_layout(env))
        return out

    fixed = layouts(make_minigrid_gym("multiroom", layout_seed=1), 3)
    assert fixed[0] == fixed[1] == fixed[2]
    assert layouts(make_minigrid_gym("multiroom", layout_seed=2), 1)[0] != fixed[0]
    assert len(set(layouts(make_minigrid_gym("multiroom", layout_seed=None, seed=0), 5))) > 1


def test_specs_hold_and_random_play_does_not_reach_the_goal():
    env = make_single_env("doorkey8", seed=0)
    check_env_specs(env)
    assert task_spec("doorkey8").family == "minigrid" and task_spec("doorkey8").obs_key == "pixels"
    check_env_specs(make_env("multiroom", num_envs=2))
    penv = ParallelEnv(2, lambda: make_single_env("multiroom"))
    try:
        check_env_specs(penv)
    finally:
        penv.close()
    td = make_env("multiroom", num_envs=2).rollout(200, break_when_any_done=False)
    assert td["next", "is_success"].sum() == 0  # random play does not reach MultiRoom's goal
    assert td["next", "agent_cell"].shape == (2, 200, 3)


#: MiniGrid's actions and direction vectors (``minigrid.core.constants.DIR_TO_VEC``): 0 right, 1 down, 2 left, 3 up
TURN_RIGHT, FORWARD = 1, 2
DIR_TO_VEC = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _next_to_the_goal(u) -> tuple[int, int]:
    """Put the agent of MiniGridEnv ``u`` on a free cell beside the goal, one right turn
    away from facing it; returns the goal's cell."""
    (goal,) = [
        (x, y)
        for x in range(u.width)
        for y in range(u.height)
        if (c := u.grid.get(x, y)) is not None and c.type == "goal"
    ]
    for d, (dx, dy) in enumerate(DIR_TO_VEC):
        cell = (goal[0] - dx, goal[1] - dy)
        if u.grid.get(*cell) is None:
            u.agent_pos, u.agent_dir = cell, (d - 1) % 4
            return goal
    raise AssertionError(f"no free cell beside the goal at {goal}")


def test_success_is_reported_on_the_step_that_reaches_the_goal():
    """A turn beside the goal: no success; the step forward onto it: MiniGrid's reward
    1 - 0.9 * step_count / max_steps, terminated, is_success 1 (gym info, the TorchRL
    env's td, and one sub-env of the vector env)."""
    g = make_minigrid_gym("multiroom")
    g.reset()
    goal = _next_to_the_goal(g.unwrapped)
    _, reward, terminated, truncated, info = g.step(TURN_RIGHT)
    assert (reward, terminated, truncated, info["is_success"]) == (0, False, False, 0.0)
    _, reward, terminated, truncated, info = g.step(FORWARD)
    assert tuple(int(v) for v in g.unwrapped.agent_pos) == goal
    assert reward == pytest.approx(1 - 0.9 * 2 / g.unwrapped.max_steps) and reward > 0
    assert terminated and not truncated and info["is_success"] == 1.0

    from torchrl_adventurer.envs.snapshot import gym_env_of, gym_sub_envs

    env = make_single_env("multiroom")
    td = env.reset()
    _next_to_the_goal(gym_env_of(env).unwrapped)
    td["action"] = torch.tensor(TURN_RIGHT)
    td = env.step(td)["next"]
    assert td["is_success"].item() == 0 and not td["terminated"].item() and td["reward"].item() == 0
    td["action"] = torch.tensor(FORWARD)
    td = env.step(td)["next"]
    assert td["is_success"].item() == 1 and td["terminated"].item() and td["done"].item()
    assert td["reward"].item() == pytest.approx(1 - 0.9 * 2 / 80)  # MultiRoom-N4-S5: 20 steps a room

    vec = make_env("multiroom", num_envs=2, vector=True)
    td = vec.reset()
    _next_to_the_goal(gym_sub_envs(vec)[1].unwrapped)
    td["action"] = torch.tensor([TURN_RIGHT, TURN_RIGHT])
    td = vec.step(td)["next"]
    assert td["is_success"].flatten().tolist() == [0, 0]
    td["action"] = torch.tensor([TURN_RIGHT, FORWARD])
    td = vec.step(td)["next"]
    assert td["is_success"].flatten().tolist() == [0, 1] and td["terminated"].flatten().tolist() == [False, True]
    assert td["reward"][0].item() == 0 and td["reward"][1].item() > 0


def test_snapshot_restore_replays_exactly():
    env = make_single_env("keycorridor_s3r3", seed=0)
    td = env.reset()
    rng = np.random.default_rng(1)
    for _ in range(20):
        td["action"] = torch.tensor(int(rng.integers(7)))
        td = env.step(td)["next"]
    state = snapshot(env)
    actions = [int(rng.integers(7)) for _ in range(15)]

    def play(start):
        out, cur = [], start
        for a in actions:
            cur["action"] = torch.tensor(a)
            cur = env.step(cur)["next"]
            out.append(cur["pixels"].clone())
        return out

    a = play(restore(env, state))
    b = play(restore(env, state))
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_vector_env_of_minigrid_runs_the_resettable_memory():
    from torchrl.envs import Compose

    from torchrl_adventurer.envs import NoveltyTransform
    from torchrl_adventurer.envs.memory import NoveltyMemory, ResetToNovelState
    from torchrl_adventurer.novelty import make_estimator

    env = make_env("multiroom", num_envs=2, snapshots=True, vector=True)
    est = make_estimator("rnd", (3, 28, 28), latent_dim=8, hidden=8, channels=(8, 8, 8))
    env.append_transform(
        Compose(NoveltyTransform(est, in_keys=["pixels"]), ResetToNovelState(NoveltyMemory(8, epoch_length=100)))
    )
    td = env.rollout(400, break_when_any_done=False)
    assert td["next", "reset_from_memory"].any()  # MultiRoom's 120-step cap: episodes restart from memory
    assert env.batch_size == (2,) and not isinstance(env.base_env, SerialEnv)  # one SyncVectorEnv, restored per sub-env


def _pixel(png: np.ndarray, ax, x: float, y: float) -> np.ndarray:
    """The RGB of the saved PNG at the data point (x, y) of ``ax`` (display y grows upwards, rows downwards)."""
    px, py = ax.transData.transform((x, y))
    return png[int(round(png.shape[0] - py)), int(round(px)), :3]


def test_visit_and_novelty_maps(tmp_path, monkeypatch):
    import matplotlib
    import matplotlib.figure
    import matplotlib.image
    from matplotlib.colors import LogNorm

    from torchrl_adventurer.maps import (
        minigrid_novelty_grid,
        minigrid_views,
        plot_minigrid_maps,
        rank_correlation,
        reachable_cells,
    )
    from torchrl_adventurer.novelty import make_estimator

    saved, savefig = [], matplotlib.figure.Figure.savefig
    monkeypatch.setattr(
        matplotlib.figure.Figure, "savefig", lambda self, *a, **k: saved.append(self) or savefig(self, *a, **k)
    )
    env = make_minigrid_gym("multiroom")
    env.reset()
    u = env.unwrapped
    cells = reachable_cells(u)
    assert tuple(int(v) for v in u.agent_pos) in cells and len(cells) < u.width * u.height / 2
    est = make_estimator("rnd", (3, 28, 28), latent_dim=8, hidden=8, channels=(8, 8, 8))
    nov = minigrid_novelty_grid("multiroom", est)
    free = ~np.isnan(nov)
    assert free.sum() > 0 and all((x, y) in cells for y, x in zip(*np.nonzero(free)))
    # each free cell's novelty: the mean of the estimator's scores of the 4 views from it
    views, where = minigrid_views(env)
    assert views.shape[1:] == (3, 28, 28) and (where[0::4] == where[3::4]).all() and free.sum() == len(where) // 4
    scores = est.score(torch.from_numpy(views)).reshape(-1, 4).mean(-1)
    for (x, y, _), b in zip(where[::4], scores.tolist()):
        assert nov[y, x] == pytest.approx(b, rel=1e-5), (x, y)

    # the figure: the counts drawn at [y, x], NaN elsewhere; the novelty grid as computed
    floor = sorted(c for c in cells if u.grid.get(*c) is None)  # empty floor: no door, no goal
    visits = dict(zip(floor[:: len(floor) // 5][:5], (1, 3, 10, 30, 100)))
    assert len(visits) == 5
    plot_minigrid_maps("multiroom", visits, tmp_path / "maps.png", estimator=est)
    (fig,) = saved
    _, visit_ax, nov_ax = fig.axes[:3]
    counts = np.full((u.height, u.width), np.nan)
    for (x, y), n in visits.items():
        counts[y, x] = n
    np.testing.assert_array_equal(visit_ax.get_images()[1].get_array().filled(np.nan), counts)
    np.testing.assert_allclose(nov_ax.get_images()[1].get_array().filled(np.nan), nov, rtol=1e-6)
    rho = rank_correlation(list(visits.values()), [nov[y, x] for x, y in visits])
    assert visit_ax.get_title() == "visits: 5 cells" and f"(rank corr. with steps: {rho:.2f})" in nov_ax.get_title()

    # the PNG: each visited cell in its count's colour (log scale, 1 to 100); a run that visited nothing has none
    visited = plot_minigrid_maps("multiroom", visits, tmp_path / "visited.png")
    nothing = plot_minigrid_maps("multiroom", {}, tmp_path / "nothing.png")
    (a, b) = (matplotlib.image.imread(p) for p in (visited, nothing))
    viridis, norm = matplotlib.colormaps["viridis"], LogNorm(vmin=1, vmax=100)
    for (x, y), n in visits.items():
        colour = np.array(viridis(norm(n))[:3])
        np.testing.assert_allclose(_pixel(a, saved[1].axes[1], x, y), colour, atol=2 / 255, err_msg=str((x, y)))
        assert np.abs(_pixel(b, saved[2].axes[1], x, y) - colour).max() > 0.1, (x, y)
    assert saved[2].axes[1].get_title() == "visits: 0 cells"
