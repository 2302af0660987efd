"""MiniGrid (Farama ``minigrid``) tasks with pixel observations (or the
symbolic 7 x 7 x 3 encoding the literature reports on), on one fixed layout
(the "singleton" setting) or a new layout every episode (procedural).

MiniGrid is where exploration decides success at this machine's budgets: a
uniform-random policy never finds the goal of MultiRoom-N4-S5 or
DoorKey-16x16 within their step caps, and plain PPO sees no reward to learn
from, while a novelty bonus walks the agent through the rooms. E3B and NovelD
report that global novelty bonuses such as RND do poorly when every episode
draws a new layout, so the fixed layout is the main task and the procedural
one is reported beside it.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np

from .snapshot import check_snapshot_env, gym_env_id, minigrid_state, set_minigrid_state

__all__ = [
    "MINIGRID_OBS",
    "MINIGRID_TASKS",
    "MiniGridPixels",
    "MiniGridSymbolic",
    "egocentric_image",
    "make_minigrid_gym",
    "symbolic_planes",
]

MINIGRID_TASKS = {
    "multiroom": "MiniGrid-MultiRoom-N4-S5-v1",
    "doorkey16": "MiniGrid-DoorKey-16x16-v0",
    "keycorridor_s3r3": "MiniGrid-KeyCorridorS3R3-v0",
    "obstructedmaze_1dl": "MiniGrid-ObstructedMaze-1Dl-v0",
    "doorkey8": "MiniGrid-DoorKey-8x8-v0",
}
#: the observations a MiniGrid task can give (``make_minigrid_gym(obs=...)``, recipe key ``minigrid_obs``)
MINIGRID_OBS = ("pixels", "symbolic")


@functools.cache
def _constants() -> dict:
    from minigrid.core.constants import OBJECT_TO_IDX
    from minigrid.core.world_object import Wall

    return {"outside": Wall(), "empty": (OBJECT_TO_IDX["empty"], 0, 0)}


def egocentric_image(u) -> np.ndarray:
    """``u.gen_obs()["image"]`` of a ``MiniGridEnv`` ``u``, computed on lists.

    MiniGrid builds its egocentric view from ``Grid`` objects: a sliced copy
    of the grid, one rotated copy per quarter turn, the occlusion pass and the
    encoding, each a loop of ``Grid.get`` / ``Grid.set`` calls; a profile of
    the recipe on MultiRoom put over half of each env step there. This is the
    same computation cell for cell on nested lists (``Grid.slice`` with walls
    outside the grid, ``Grid.rotate_left`` ``agent_dir + 1`` times,
    ``Grid.process_vis``, the carried object at the agent's cell,
    ``Grid.encode``), equal to MiniGrid's own on random walks of every task
    here (``tests/envs/test_minigrid.py``; minigrid is pinned with the
    adapter's versions, ``envs.snapshot.WRITTEN_FOR``). The recipe's envs step
    1.5-1.7x faster with it (``benchmarks/pipeline.py --env multiroom``, README).
    """
    n = u.agent_view_size
    top_x, top_y, _, _ = u.get_view_exts()
    grid = u.grid
    w, h, cells = grid.width, grid.height, grid.grid
    outside = _constants()["outside"]
    # view[i][j]: column i, row j of the slice, as Grid.slice lays it out
    view = [
        [cells[y * w + x] if 0 <= x < w and 0 <= y < h else outside for y in range(top_y, top_y + n)]
        for x in range(top_x, top_x + n)
    ]
    for _ in range((u.agent_dir + 1) % 4):  # Grid.rotate_left: new[a][b] = old[n - 1 - b][a]
        view = [[view[n - 1 - b][a] for b in range(n)] for a in range(n)]
    ax, ay = n // 2, n - 1
    if u.see_through_walls:
        mask = [[True] * n for _ in range(n)]
    else:  # Grid.process_vis: light spreads row by row from the agent, stopped by opaque cells
        mask = [[False] * n for _ in range(n)]
        mask[ax][ay] = True
        order = [(i, 1) for i in range(n - 1)] + [(i, -1) for i in range(n - 1, 0, -1)]
        for j in range(n - 1, -1, -1):
            for i, step in order:
                if not mask[i][j]:
                    continue
                c = view[i][j]
                if c is not None and not c.see_behind():
                    continue
                mask[i + step][j] = True  # rightwards across the row, then leftwards
                if j > 0:
                    mask[i + step][j - 1] = True
                    mask[i][j - 1] = True
    view[ax][ay] = u.carrying if u.carrying else None
    empty, unseen = _constants()["empty"], (0, 0, 0)
    return np.array(
        [
            [(empty if c is None else c.encode()) if m else unseen for c, m in zip(col, mcol)]
            for col, mcol in zip(view, mask)
        ],
        np.uint8,
    )


class MiniGridPixels(gym.Wrapper):
    """The agent's egocentric 7 x 7 view as pixels, and the facts the metrics need.

    Observations are a dict: ``pixels`` (uint8 ``[3, 7 * tile, 7 * tile]``,
    channels first) and ``agent_cell`` (int64 ``[3]``: x, y and the index of
    the room the agent is in, for the visit counts).

    The pixels are MiniGrid's own tiles (``Grid.render_tile``, with the agent
    drawn facing up at the bottom centre, as ``RGBImgPartialObsWrapper``
    shows it), laid out from the egocentric encoding the env computes at every
    step anyway; each distinct (object, colour, state) tile is rendered once
    and looked up after. The frames equal MiniGrid's own POV render
    (``get_pov_render``) pixel for pixel (``tests/envs/test_minigrid.py``), but
    ``RGBImgPartialObsWrapper`` re-renders the view tile by tile at every step
    and capped the env at about 1,800 steps/s here.
    ``info["is_success"]`` is 1.0 on the step that reaches the goal.

    Args:
        env: a MiniGrid env.

    Keyword Args:
        tile: pixels per grid cell. Default: 4 (28 x 28 images: the policy and
            the estimators stay cheap, and a cell still shows its object and
            colour).
        layout_seed: reset every episode with this seed, so every episode has
            the same layout (the singleton setting); ``None`` draws a new layout
            every episode (procedural). Default: 1.
    """

    #: the observation's key, the one the policy and the estimators read
    obs_key = "pixels"

    def __init__(self, env: gym.Env, *, tile: int = 4, layout_seed: int | None = 1):
        super().__init__(env)
        if tile <= 0:
            raise ValueError(f"tile must be positive, got {tile}")
        self.tile = int(tile)
        self.layout_seed = layout_seed
        self._index: dict[tuple, int] = {}
        self._tiles: list[np.ndarray] = []
        self._table = np.zeros((0, self.tile, self.tile, 3), np.uint8)
        # tile index of each cell code (type << 8 | colour << 4 | state), -1 until rendered; row 1: the agent's cell
        self._lut = np.full((2, 1 << 12), -1, np.int64)
        u = env.unwrapped
        _use_egocentric_image(u)
        view = u.agent_view_size
        self._agent_row = np.zeros((view, view), np.int64)  # the lookup table's row of each view cell
        self._agent_row[view // 2, view - 1] = 1  # the agent, drawn facing up at the bottom centre
        side = view * self.tile
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Box(0, 255, (3, side, side), np.uint8),
                "agent_cell": gym.spaces.Box(0, 10_000, (3,), np.int64),
            }
        )

    def _tile(self, code: tuple[int, int, int], agent: bool) -> int:
        """Index of the rendered tile of an encoded cell in the lookup table."""
        key = (*code, agent)
        idx = self._index.get(key)
        if idx is None:
            from minigrid.core.grid import Grid
            from minigrid.core.world_object import WorldObj

            kind = code[0]
            if kind == 0:  # unseen
                img = np.zeros((self.tile, self.tile, 3), np.uint8)
            else:
                obj = None if kind == 1 else WorldObj.decode(*code)  # 1: empty
                img = np.asarray(
                    Grid.render_tile(obj, agent_dir=3 if agent else None, highlight=True, tile_size=self.tile), np.uint8
                )
            self._tiles.append(img)
            self._table = np.stack(self._tiles).astype(np.uint8)
            idx = self._index[key] = len(self._tiles) - 1
        return idx

    def _obs(self, image: np.ndarray) -> dict:
        u = self.env.unwrapped
        view = u.agent_view_size
        if image.max() >= 16:
            raise ValueError(
                "MiniGrid cell encodings are expected below 16 (type, colour, state), "
                f"got {image.reshape(-1, 3).max(0).tolist()}"
            )
        codes = (image[..., 0].astype(np.int64) << 8) | (image[..., 1].astype(np.int64) << 4) | image[..., 2]  # [x, y]
        agent = self._agent_row
        idx = self._lut[agent, codes]
        if (idx < 0).any():
            for a, c in {(int(a), int(c)) for a, c in zip(agent[idx < 0], codes[idx < 0])}:
                self._lut[a, c] = self._tile((c >> 8, (c >> 4) & 15, c & 15), bool(a))
            idx = self._lut[agent, codes]
        tiles = self._table[idx.T]  # [y, x, t, t, 3]
        frame = tiles.transpose(4, 0, 2, 1, 3).reshape(3, view * self.tile, view * self.tile)
        return {"pixels": np.ascontiguousarray(frame), "agent_cell": self._agent_cell()}

    def _agent_cell(self) -> np.ndarray:
        """The agent's x, y and room index (``agent_cell``)."""
        px, py = (int(v) for v in self.env.unwrapped.agent_pos)
        return np.array([px, py, self._room(px, py)], np.int64)

    def observe(self) -> dict:
        """The observation of the env's current state (after the state was
        changed by hand, e.g. the agent placed on a cell)."""
        return self._obs(self.env.unwrapped.gen_obs()["image"])

    def _room(self, x: int, y: int) -> int:
        """The index of the room holding (x, y): MultiRoom lists its rooms;
        other layouts count as one room."""
        rooms = getattr(self.env.unwrapped, "rooms", None)
        if not rooms:
            return 0
        for i, room in enumerate(rooms):
            (top_x, top_y), (w, h) = getattr(room, "top", (0, 0)), getattr(room, "size", (0, 0))
            if top_x <= x < top_x + w and top_y <= y < top_y + h:
                return i
        return 0

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=self.layout_seed if self.layout_seed is not None else seed, options=options)
        return self._obs(obs["image"]), {**info, "is_success": np.float32(0.0)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return (
            self._obs(obs["image"]),
            reward,
            terminated,
            truncated,
            {**info, "is_success": np.float32(terminated and reward > 0)},
        )

    # ---- snapshots (the resettable premise)
    def snapshot(self) -> dict:
        """The grid (doors open, keys picked up), the agent's position,
        direction and carried object, and the step count
        (:func:`~torchrl_adventurer.envs.snapshot.minigrid_state`)."""
        return {"env_id": gym_env_id(self.env), **minigrid_state(self.env.unwrapped)}

    def restore(self, state: dict, *, new_episode: bool = False) -> dict:
        """Restore a :meth:`snapshot`; ``new_episode=True`` starts the step
        count (and so the episode's step cap) at 0."""
        check_snapshot_env(state, self.env)
        set_minigrid_state(self.env.unwrapped, state, new_episode=new_episode)
        return self.observe()


@functools.cache
def _plane_sizes() -> tuple[int, int, int]:
    """How many planes each field of a cell's encoding (object type, colour, state) takes in :func:`symbolic_planes`."""
    from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

    return len(OBJECT_TO_IDX), len(COLOR_TO_IDX), len(STATE_TO_IDX)


def symbolic_planes(image: np.ndarray) -> np.ndarray:
    """MiniGrid's egocentric encoding ``[x, y, 3]`` (object type, colour,
    state of each cell, as ``gen_obs()["image"]`` gives it) as one-hot planes
    ``[20, y, x]`` (11 object types, 6 colours, 3 door states), uint8 0 or
    255, laid out as the pixels are (the agent at the bottom centre).

    255, not 1: every image path of the package (the policy's conv trunk,
    the estimators) scales uint8 inputs by 1/255, so a lit plane reads as 1.0
    and the inputs keep the scale the networks were sized for.

        >>> image = np.zeros((7, 7, 3), np.uint8)
        >>> image[3, 6] = (4, 2, 1)  # a closed blue door at x=3, y=6
        >>> planes = symbolic_planes(image)
        >>> planes.shape, int(planes.sum() // 255)
        ((20, 7, 7), 147)
        >>> [int(c) for c in np.flatnonzero(planes[:, 6, 3])]  # door, blue, closed
        [4, 13, 18]
    """
    sizes = _plane_sizes()
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"symbolic_planes takes MiniGrid's [x, y, 3] encoding, got shape {image.shape}")
    if any(int(image[..., f].max()) >= n for f, n in enumerate(sizes)):
        raise ValueError(
            f"MiniGrid cell encodings must lie below {sizes} (object type, colour, state), "
            f"got maxima {image.reshape(-1, 3).max(0).tolist()}"
        )
    w, h = image.shape[:2]
    planes = np.zeros((sum(sizes), h, w), np.uint8)
    ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    for field, offset in enumerate(np.cumsum((0, *sizes[:-1]))):
        planes[offset + image[..., field].T, ys, xs] = 255
    return planes


class MiniGridSymbolic(MiniGridPixels):
    """:class:`MiniGridPixels` with MiniGrid's symbolic 7 x 7 x 3 view instead
    of pixels: the observation ``symbolic`` is :func:`symbolic_planes` of the
    egocentric encoding (uint8 ``[20, 7, 7]``), what RIDE, NovelD and E3B
    report their MiniGrid results on; ``agent_cell``, ``is_success``,
    layouts and snapshots as in :class:`MiniGridPixels`."""

    obs_key = "symbolic"

    def __init__(self, env: gym.Env, *, layout_seed: int | None = 1):
        super().__init__(env, layout_seed=layout_seed)
        view = env.unwrapped.agent_view_size
        self.observation_space = gym.spaces.Dict(
            {
                "symbolic": gym.spaces.Box(0, 255, (sum(_plane_sizes()), view, view), np.uint8),
                "agent_cell": gym.spaces.Box(0, 10_000, (3,), np.int64),
            }
        )

    def _obs(self, image: np.ndarray) -> dict:
        return {"symbolic": symbolic_planes(image), "agent_cell": self._agent_cell()}


def _use_egocentric_image(u) -> None:
    """Let a ``MiniGridEnv`` compute its observations with :func:`egocentric_image`
    (its ``step`` and ``reset`` call ``gen_obs``). Envs whose class changes how the
    view is made keep their own ``gen_obs``."""
    from minigrid.minigrid_env import MiniGridEnv

    if not isinstance(u, MiniGridEnv):
        return
    cls = type(u)
    if any(
        getattr(cls, name) is not getattr(MiniGridEnv, name) for name in ("gen_obs", "gen_obs_grid", "get_view_exts")
    ):
        return
    u.gen_obs = _GenObs(u)


class _GenObs:
    """``MiniGridEnv.gen_obs`` with its image from :func:`egocentric_image`
    (an object rather than a bound method, so that the env still pickles)."""

    def __init__(self, u):
        self.u = u

    def __call__(self) -> dict:
        u = self.u
        return {"image": egocentric_image(u), "direction": u.agent_dir, "mission": u.mission}


def make_minigrid_gym(
    task: str,
    *,
    obs: str = "pixels",
    tile: int = 4,
    layout_seed: int | None = 1,
    max_episode_steps: int | None = None,
    seed: int | None = None,
) -> MiniGridPixels:
    """Build a MiniGrid task by short name (``multiroom``, ``doorkey16``, ...) or
    id, observed as ``obs``: ``pixels`` (:class:`MiniGridPixels`, ``tile``
    pixels a cell) or ``symbolic`` (:class:`MiniGridSymbolic`)."""
    if obs not in MINIGRID_OBS:
        raise ValueError(f"obs={obs!r}: a MiniGrid task is observed as one of {', '.join(MINIGRID_OBS)}")
    try:
        import minigrid  # noqa: F401  (registers the MiniGrid-* ids)
    except ImportError:
        raise ImportError(
            "MiniGrid tasks need the minigrid package: pip install 'torchrl-adventurer[minigrid]'"
        ) from None
    env_id = MINIGRID_TASKS.get(task, task)
    if env_id not in gym.registry:
        raise ValueError(f"unknown MiniGrid task {task!r}; known: {', '.join(MINIGRID_TASKS)} or a 'MiniGrid-...' id")
    kwargs = {} if max_episode_steps is None else {"max_steps": max_episode_steps}
    base = gym.make(env_id, **kwargs)
    env = (
        MiniGridPixels(base, tile=tile, layout_seed=layout_seed)
        if obs == "pixels"
        else MiniGridSymbolic(base, layout_seed=layout_seed)
    )
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env
