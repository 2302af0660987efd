"""Pictures of where a run went: visit and novelty maps on MiniGrid's layout
and on Montezuma's Revenge's rooms.

A curve of "cells visited" says how much was explored; a map says where. The
novelty panel shows what drives the agent: the estimator's score of what the
agent sees from each place, low where it has been often, high where not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .envs.atari import MONTEZUMA_RAM_CELL, make_atari_gym
from .envs.minigrid import make_minigrid_gym
from .metrics import CELL_BIN, OBJECT_BIN
from .novelty.base import NoveltyEstimator

__all__ = [
    "MONTEZUMA_PYRAMID",
    "minigrid_novelty_grid",
    "montezuma_novelty_cells",
    "plot_fetch_coverage",
    "plot_minigrid_maps",
    "minigrid_views",
    "plot_montezuma_maps",
    "rank_correlation",
    "reachable_cells",
]

#: the first level's 24 rooms, row by row from the top, centred as on the game's map (room 1 is the start)
MONTEZUMA_PYRAMID = ((0, 1, 2), (3, 4, 5, 6, 7), (8, 9, 10, 11, 12, 13, 14), (15, 16, 17, 18, 19, 20, 21, 22, 23))
#: the part of the 160 x 210 screen a room is drawn in (below the score, lives and inventory)
_ROOM_ROWS = (47, 210)
#: screen row of the player's middle = _Y_TOP - RAM y (measured with ale-py: y = 148 -> rows 162-175, y = 235 -> 75-88)
_Y_TOP = 316
_START_ROOM = 1


def _save(fig, out_png: str | Path, title: str = "", *, dpi: int = 100) -> Path:
    """Title, write and close a figure."""
    import matplotlib.pyplot as plt

    if title:
        fig.suptitle(title)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=dpi)
    plt.close(fig)
    return out_png


def rank_correlation(a, b) -> float:
    """Spearman's rank correlation of two equally long sequences (tied values
    share their average rank; NaN for fewer than 3 values, or where either is
    constant): how closely novelty falls as the steps spent in a place grow,
    whatever the two scales."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) != len(b):
        raise ValueError(f"rank_correlation needs sequences of one length, got {len(a)} and {len(b)}")
    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(np.corrcoef(_average_ranks(a), _average_ranks(b))[0, 1])


def _average_ranks(x: np.ndarray) -> np.ndarray:
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    last = np.cumsum(counts) - 1  # 0-based rank of each distinct value's last copy
    return (last - (counts - 1) / 2)[inverse]


def reachable_cells(u) -> set[tuple[int, int]]:
    """Cells reachable from the agent's start through anything but walls (doors,
    keys and other objects count as passable): the layout proper, without the
    empty space MultiRoom leaves around its rooms."""
    seen, todo = {tuple(int(v) for v in u.agent_pos)}, [tuple(int(v) for v in u.agent_pos)]
    while todo:
        x, y = todo.pop()
        for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if (nx, ny) in seen or not (0 <= nx < u.width and 0 <= ny < u.height):
                continue
            cell = u.grid.get(nx, ny)
            if cell is not None and cell.type == "wall":
                continue
            seen.add((nx, ny))
            todo.append((nx, ny))
    return seen


def minigrid_views(env) -> tuple[np.ndarray, np.ndarray]:
    """The agent's view from every free cell it can reach on ``env``'s current
    layout (a :class:`MiniGridPixels` or :class:`MiniGridSymbolic` env), in each of the 4 directions:
    ``views`` ``[4 n, C, H, W]`` (cell by cell, directions 0-3 within a cell) and
    each view's ``(x, y, room)`` ``[4 n, 3]``. The agent is placed by hand, so
    reset the env before playing on."""
    u = env.unwrapped
    views, where = [], []
    for x, y in sorted(reachable_cells(u)):
        cell = u.grid.get(x, y)
        if cell is not None and not cell.can_overlap():
            continue
        for d in range(4):
            u.agent_pos, u.agent_dir = (x, y), d
            obs = env.observe()
            views.append(obs[env.obs_key])
            where.append(obs["agent_cell"])
    return np.stack(views), np.stack(where)


@torch.no_grad()
def minigrid_novelty_grid(
    task: str, estimator: NoveltyEstimator, *, layout_seed: int = 1, obs: str = "pixels"
) -> np.ndarray:
    """The estimator's novelty of the agent's view from every free cell the
    agent can reach, averaged over the 4 directions (NaN elsewhere):
    ``[height, width]``. Views are made by placing the agent on the cell of
    the freshly reset layout and rendering what it would see (``obs``: as
    pixels or symbolic, what the estimator was trained on)."""
    env = make_minigrid_gym(task, obs=obs, layout_seed=layout_seed)
    env.reset()
    u = env.unwrapped
    out = np.full((u.height, u.width), np.nan)
    views, where = minigrid_views(env)
    scores = estimator.score(torch.from_numpy(views)).reshape(-1, 4).mean(-1).numpy()
    for (x, y, _), b in zip(where[::4], scores):
        out[y, x] = b
    env.close()
    return out


def plot_minigrid_maps(
    task: str,
    visits: dict[tuple[int, int], int],
    out_png: str | Path,
    *,
    estimator: NoveltyEstimator | None = None,
    layout_seed: int = 1,
    obs: str = "pixels",
    title: str = "",
) -> Path:
    """Three panels: the layout, the steps spent on each cell (log colour
    scale, over the run), and, with ``estimator``, the novelty of the view
    from each cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    env = make_minigrid_gym(task, layout_seed=layout_seed)
    env.reset()
    u = env.unwrapped
    layout = u.grid.render(16, agent_pos=u.agent_pos, agent_dir=u.agent_dir)
    count = np.full((u.height, u.width), np.nan)
    for (x, y), n in visits.items():
        count[y, x] = n
    panels = 3 if estimator is not None else 2
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 4.4))
    extent = (-0.5, u.width - 0.5, u.height - 0.5, -0.5)
    xs, ys = zip(*reachable_cells(u))
    box = (min(xs) - 1.5, max(xs) + 1.5, max(ys) + 1.5, min(ys) - 1.5)  # the layout and its outer walls
    axes[0].imshow(layout, extent=extent)
    axes[0].set_title("layout (agent at the start, goal green)")
    axes[1].imshow(layout, extent=extent, alpha=0.35)
    im = axes[1].imshow(
        count, extent=extent, cmap="viridis", norm=LogNorm(vmin=1, vmax=max(2, np.nanmax(count) if visits else 2))
    )
    fig.colorbar(im, ax=axes[1], fraction=0.046, label="agent steps on the cell")
    axes[1].set_title(f"visits: {len(visits)} cells")
    if estimator is not None:
        nov = minigrid_novelty_grid(task, estimator, layout_seed=layout_seed, obs=obs)
        axes[2].imshow(layout, extent=extent, alpha=0.35)
        im = axes[2].imshow(nov, extent=extent, cmap="magma")
        fig.colorbar(im, ax=axes[2], fraction=0.046, label="novelty B(s) of the view")
        both = [(n, nov[y, x]) for (x, y), n in visits.items() if np.isfinite(nov[y, x])]
        rho = rank_correlation(*zip(*both)) if len(both) >= 3 else float("nan")
        axes[2].set_title(f"novelty of the view from each cell\n(rank corr. with steps: {rho:.2f})")
    for ax in axes:
        ax.set_xticks([]), ax.set_yticks([])
        ax.set_xlim(box[0], box[1]), ax.set_ylim(box[2], box[3])
    env.close()
    if title:
        fig.suptitle(title)
    fig.tight_layout()  # after the title, which it makes room for
    return _save(fig, out_png)


def _montezuma_start(seed: int = 0):
    """Montezuma after 30 no-ops from a reset (the player standing at the start), and that state."""
    env = make_atari_gym("montezuma", sticky_prob=0.0, seed=seed)
    env.reset(seed=seed)
    for _ in range(30):
        env.step(0)
    return env, env.ale.cloneState()


def _place(env, state, x: int, y: int):
    """The observation of ``state`` with the player moved to RAM position (x, y): ALE draws the
    player where RAM bytes 42 / 43 say, so one no-op step renders it there."""
    env.ale.restoreState(state)
    env.ale.setRAM(MONTEZUMA_RAM_CELL[1], x)
    env.ale.setRAM(MONTEZUMA_RAM_CELL[2], y)
    obs, *_ = env.step(0)
    return obs


@torch.no_grad()
def montezuma_novelty_cells(
    estimator: NoveltyEstimator, cells, *, last_frames: int | None = 1, seed: int = 0
) -> dict[tuple[int, int], float]:
    """The estimator's novelty of the start room with the player placed at the
    middle of each 8-pixel cell ``(x // 8, y // 8)`` in ``cells``: frames made
    by restoring the start state and writing the player's position into RAM,
    then scored as the recipe scores them (the ``last_frames`` newest frames).
    Only the start room: ALE redraws a room only when the game enters it, so a
    room written into RAM keeps the start room's objects."""
    env, state = _montezuma_start(seed)
    cells = sorted(cells)
    frames = [
        _place(env, state, bx * CELL_BIN + CELL_BIN // 2, by * CELL_BIN + CELL_BIN // 2)["pixels"] for bx, by in cells
    ]
    env.close()
    if not cells:
        return {}
    obs = torch.from_numpy(np.stack(frames))
    if last_frames is not None:
        obs = obs[:, -last_frames:]
    return dict(zip(cells, estimator.score(obs).tolist()))


def _cell_grid(values: dict[tuple[int, int], float]) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Cell values on a grid in screen coordinates: x bins across, y bins from high (top) to low."""
    top, bottom = (_Y_TOP - _ROOM_ROWS[0]) // CELL_BIN, (_Y_TOP - _ROOM_ROWS[1]) // CELL_BIN
    if values:
        top = max(top, max(by for _, by in values))
        bottom = min(bottom, min(by for _, by in values))
    grid = np.full((top - bottom + 1, 160 // CELL_BIN), np.nan)
    for (bx, by), v in values.items():
        if 0 <= bx < grid.shape[1]:
            grid[top - by, bx] = v
    # extent in screen pixels: bin by covers RAM y [8 by, 8 by + 8), drawn at rows _Y_TOP - y
    extent = (0, 160, _Y_TOP - CELL_BIN * bottom, _Y_TOP - CELL_BIN * (top + 1))
    return grid, extent


def _draw_cells(ax, cells: dict[tuple[int, int], float], x0: float, y0: float, **style):
    """Cell values drawn on the room tile whose top-left corner is (x0, y0) (screen pixels); returns the image."""
    if not cells:
        return None
    grid, (left, right, bottom, top) = _cell_grid(cells)
    return ax.imshow(
        grid,
        extent=(x0 + left, x0 + right, y0 + bottom - _ROOM_ROWS[0], y0 + top - _ROOM_ROWS[0]),
        alpha=0.85,
        zorder=2,
        interpolation="nearest",
        **style,
    )


def plot_montezuma_maps(
    visits: dict[tuple[int, int, int], int],
    out_png: str | Path,
    *,
    estimator: NoveltyEstimator | None = None,
    last_frames: int | None = 1,
    title: str = "",
) -> Path:
    """Where a Montezuma run went, as in Go-Explore's archive pictures: the
    first level's rooms as tiles of the pyramid, each 8-pixel cell coloured by
    the steps spent in it (``ExplorationMetrics.binned``, log scale), the start
    room drawn under its cells, unvisited rooms grey; the start room again,
    larger; and, with ``estimator``, the novelty of the start room with the
    player placed in each visited cell (:func:`montezuma_novelty_cells`):
    low where the agent has spent many steps, high at the places it rarely
    reached."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    env, state = _montezuma_start()
    env.ale.restoreState(state)
    screen = env.ale.getScreenRGB()[_ROOM_ROWS[0] : _ROOM_ROWS[1]]
    room_h = _ROOM_ROWS[1] - _ROOM_ROWS[0]
    by_room: dict[int, dict[tuple[int, int], float]] = {}
    for (room, bx, by), n in visits.items():
        by_room.setdefault(int(room), {})[(int(bx), int(by))] = float(
            max(n, 1)
        )  # runs from before the counts: a visited cell counts 1
    counted = [n for cells in by_room.values() for n in cells.values()]
    norm = LogNorm(vmin=1, vmax=max(2.0, max(counted, default=2.0)))
    panels = 3 if estimator is not None else 2
    fig, axes = plt.subplots(
        1,
        panels,
        figsize=(12 + 3.2 * (panels - 1), 4.6),
        squeeze=False,
        layout="constrained",
        gridspec_kw={"width_ratios": [9, 2.2, 2.2][:panels]},
    )
    ax = axes[0, 0]
    width = max(len(r) for r in MONTEZUMA_PYRAMID)
    im = None
    for row, rooms in enumerate(MONTEZUMA_PYRAMID):
        for i, room in enumerate(rooms):
            x0, y0 = ((width - len(rooms)) // 2 + i) * 160, row * room_h
            cells = by_room.get(room)
            if cells is None:
                ax.add_patch(plt.Rectangle((x0, y0), 160, room_h, facecolor="0.88", edgecolor="white", lw=2))
                ax.text(x0 + 80, y0 + room_h / 2, str(room), ha="center", va="center", color="0.55", fontsize=9)
                continue
            ax.add_patch(plt.Rectangle((x0, y0), 160, room_h, facecolor="black", edgecolor="white", lw=2))
            if room == _START_ROOM:
                ax.imshow(screen, extent=(x0, x0 + 160, y0 + room_h, y0), alpha=0.45, zorder=1)
            im = _draw_cells(ax, cells, x0, y0, cmap="viridis", norm=norm)
            ax.text(
                x0 + 80,
                y0 + room_h - 6,
                f"{room}: {len(cells)} cells",
                color="white",
                fontsize=7,
                ha="center",
                zorder=3,
                bbox=dict(facecolor="black", alpha=0.6, lw=0, pad=1),
            )
    ax.set_xlim(0, width * 160)
    ax.set_ylim(len(MONTEZUMA_PYRAMID) * room_h, 0)
    ax.set_aspect("equal")
    ax.set_xticks([]), ax.set_yticks([])
    n_cells = sum(len(c) for c in by_room.values())
    ax.set_title(f"visits: {n_cells} cells of 8 x 8 pixels in {len(by_room)} of the first level's 24 rooms")
    start = by_room.get(_START_ROOM, {})
    ax = axes[0, 1]
    ax.imshow(screen, extent=(0, 160, room_h, 0), alpha=0.45)
    im = _draw_cells(ax, start, 0, 0, cmap="viridis", norm=norm) or im
    ax.set_title(f"room {_START_ROOM} (start): steps per cell", fontsize=10)
    if im is not None:
        fig.colorbar(im, ax=ax, fraction=0.08, pad=0.03, label="agent steps in the cell")
    if estimator is not None:
        ax = axes[0, 2]
        nov = montezuma_novelty_cells(estimator, start, last_frames=last_frames)
        ax.imshow(screen, extent=(0, 160, room_h, 0), alpha=0.45)
        if nov:
            fig.colorbar(
                _draw_cells(ax, nov, 0, 0, cmap="magma"),
                ax=ax,
                fraction=0.08,
                pad=0.03,
                label="novelty B(s), player in the cell",
            )
        rho = rank_correlation([start[c] for c in nov], list(nov.values())) if nov else float("nan")
        ax.set_title(f"room {_START_ROOM}: novelty at the end\n(rank corr. with steps: {rho:.2f})", fontsize=10)
    for ax in axes[0, 1:]:
        ax.set_xlim(0, 160), ax.set_ylim(room_h, 0)
        ax.set_xticks([]), ax.set_yticks([])
    env.close()
    return _save(fig, out_png, title, dpi=110)


def plot_fetch_coverage(
    object_cells: dict[tuple[int, int, int], int],
    gripper_cells: dict[tuple[int, int, int], int],
    out_png: str | Path,
    *,
    title: str = "",
) -> Path:
    """Where the object and the gripper went in a robotics run: the steps spent
    in each 2 cm cube (``ExplorationMetrics.object_cells`` / ``gripper_cells``),
    summed over height for a top view (x, y) and over depth for a side view
    (x, z), log colour scale, all four panels on one scale of metres. The
    object's cloud stays at its start spots on the table until the arm moves
    it; the gripper's says how much of the workspace the arm reached."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    clouds = {"object": object_cells, "gripper": gripper_cells}
    present = {k: v for k, v in clouds.items() if v}
    cells = np.array([c for v in present.values() for c in v], dtype=np.int64).reshape(-1, 3)
    lo = cells.min(0) - 1 if len(cells) else np.zeros(3, np.int64)
    hi = cells.max(0) + 2 if len(cells) else np.ones(3, np.int64)
    fig, axes = plt.subplots(2, 2, figsize=(10, 8.4), squeeze=False, layout="constrained")
    vmax = max([n for v in present.values() for n in v.values()], default=2)
    norm = LogNorm(vmin=1, vmax=max(2, vmax))
    im = None
    for row, (name, counts) in enumerate(clouds.items()):
        for col, (a, b, view) in enumerate(((0, 1, "top view"), (0, 2, "side view"))):
            ax = axes[row, col]
            grid = np.zeros((hi[b] - lo[b], hi[a] - lo[a]))
            for c, n in counts.items():
                grid[c[b] - lo[b], c[a] - lo[a]] += max(n, 1)  # old runs counted no steps: a cube seen counts 1
            extent = (lo[a] * OBJECT_BIN, hi[a] * OBJECT_BIN, lo[b] * OBJECT_BIN, hi[b] * OBJECT_BIN)
            im = ax.imshow(
                np.where(grid > 0, grid, np.nan),
                origin="lower",
                extent=extent,
                cmap="viridis",
                norm=norm,
                interpolation="nearest",
                aspect="equal",
            )
            ax.set_facecolor("0.93")
            ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)" if b == 1 else "z (m)")
            ax.set_title(
                f"{name}, {view}: {len(counts)} cubes of 2 cm" if counts else f"{name}: not tracked on this task"
            )
            ax.grid(alpha=0.3)
    fig.colorbar(im, ax=axes, fraction=0.03, pad=0.02, label="steps in the cube (summed over the hidden axis)")
    return _save(fig, out_png, title)
