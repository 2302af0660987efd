"""Learning curves from run folders (the CSV scalars TorchRL's CSVLogger writes)."""

from __future__ import annotations

import dataclasses
import json
import textwrap
from collections import defaultdict
from pathlib import Path

import numpy as np

__all__ = [
    "exploration_curves",
    "finished_estimators",
    "plot_config_pictures",
    "plot_run_pictures",
    "plot_runs",
    "read_scalar",
    "redraw_run_pictures",
    "spike_free_ylim",
    "window_means",
]


def read_scalar(run_dir: str | Path, metric: str, max_frames: int | None = None) -> np.ndarray:
    """``[[step, value], ...]`` of one metric of one run (empty if never logged),
    only the rows logged at or before ``max_frames`` when it is given."""
    path = Path(run_dir) / "csv" / "scalars" / f"{metric}.csv"
    if not path.is_file():
        return np.zeros((0, 2))
    rows = [line.split(",") for line in path.read_text().splitlines() if line.strip()]
    out = np.array([[float(a), float(b)] for a, b in rows]).reshape(-1, 2)
    return out if max_frames is None else out[out[:, 0] <= max_frames]


def window_means(points, width: int, frames: int) -> list[float | None]:
    """Mean value of the ``(step, value)`` points of each ``width``-frame window up to ``frames``
    (a point falls in the window its step ends in: window ``i`` holds the steps in
    ``(i * width, (i + 1) * width]``); an empty window is ``None``. The last window takes a remainder
    of under half a window (a 1,000,448-frame run has 50 windows of 20k, not a 51st of 448 frames
    that one batch or a few episodes would fill).

    >>> window_means([(1, 0.0), (10, 1.0), (11, 1.0), (20, 0.0), (25, 1.0)], 10, 30)
    [0.5, 0.5, 1.0]
    """
    if width <= 0 or frames <= 0:
        raise ValueError(f"window_means needs a positive window and frame count, got width={width}, frames={frames}")
    bins: list[list[float]] = [[] for _ in range(max(1, round(frames / width)))]
    for step, value in points:
        bins[min(max(int(step) - 1, 0) // width, len(bins) - 1)].append(float(value))
    return [sum(b) / len(b) if b else None for b in bins]


def _task_ppo(c: dict) -> dict:
    """The PPO settings of a run config's task (empty for a task this version does not know)."""
    from .envs.factory import task_spec

    try:
        return task_spec(c.get("env", ""), minigrid_obs=c.get("minigrid_obs", "pixels")).ppo
    except (KeyError, ValueError):
        return {}


def _label(run_dir: Path) -> str:
    cfg = run_dir / "config.json"
    if cfg.is_file():
        c = json.loads(cfg.read_text())
        if c.get("policy") == "random":  # with the premise, its memory ranked by the estimator's novelty
            ranks = (
                "memory drawn uniformly"
                if c.get("memory_ranking") == "uniform"
                else f"{c.get('novelty')} ranks the memory"
            )
            premise = f" / resettable ({ranks})" if c.get("resettable") else ""
            return f"{c.get('env', '?')} / random policy{premise}"
        novelty = c.get("novelty", "?")
        resets = ""
        if c.get("resettable"):
            p = c.get("memory_probability", 1.0)
            rule = {  # a config from before the rule was recorded ran new_states, the default then
                "new_states": " (new states)",
                "success_gap": " (success gap)",
                "start_success": " (start success)",
                "goal_learned": " (goal learned)",
            }.get(c.get("memory_share_rule", "new_states"), "")
            resets = " / resettable" + (
                "" if p == 1.0 else f", adaptive share of resets{rule}" if p == "auto" else f", {p:g} of resets"
            )
            if c.get("memory_ranking") == "uniform":
                resets += ", memory drawn uniformly"
            if c.get("memory_policy", "policy") == "random":
                resets += ", memory's episodes played at random"
            if c.get("memory_admission", "all") == "memory":
                resets += ", memory fed by its own episodes"
        bonus = "ppo" if novelty == "none" else f"ppo + {novelty}"
        if "+" in novelty and (c.get("novelty_kwargs") or {}).get("standardize") == "scale":
            bonus += " (scaled)"
        if c.get("episodic", "none") != "none":
            bonus += " x episodic" if c["episodic"] == "product" else " + episodic"
            if c.get("episodic_embedding", "estimator") == "inverse_dynamics":
                bonus += " (E3B's embedding)"
        if novelty != "none" and c.get("intrinsic_norm") == "eq5":
            bonus += " (Eq. 5)"
        if novelty != "none" and c.get("beta", 0.3) != 0.3:
            bonus += f", beta {c['beta']:g}"
        if c.get("entropy_coef") is not None and c["entropy_coef"] != _task_ppo(c).get("entropy_coef"):
            bonus += f", entropy {c['entropy_coef']:g}"  # an arm that changes it (the task's own is not named)
        if novelty != "none" and c.get("episodic_intrinsic"):
            # what the intrinsic return does at an episode end (episodic_intrinsic)
            bonus += ", r_i bootstrapped at ends" if c["episodic_intrinsic"] == "bootstrap" else ", r_i stopped at ends"
        return f"{c.get('env', '?')} / " + bonus + resets
    return run_dir.name


def exploration_curves(run_dirs: list[str | Path]) -> tuple[str, ...]:
    """The curves that show exploration, of the runs' tasks (binned cells and
    rooms, success, object cells, ...: :func:`~torchrl_adventurer.metrics.exploration_metrics`),
    then what the intrinsic stream did (policy entropy, novelty mean,
    intrinsic reward mean and std, familiarisation:
    :data:`~torchrl_adventurer.metrics.DIAGNOSTICS`), each only if some run logged it."""
    from .metrics import DIAGNOSTICS, exploration_metrics

    envs = []
    for d in map(Path, run_dirs):
        cfg = d / "config.json"
        env = json.loads(cfg.read_text()).get("env") if cfg.is_file() else None
        if env is not None and env not in envs:
            envs.append(env)
    names = dict.fromkeys(m for env in envs for m in exploration_metrics(env))
    names.update(dict.fromkeys(DIAGNOSTICS))
    return tuple(m for m in names if any(len(read_scalar(d, m)) for d in run_dirs))


def spike_free_ylim(
    arms: list[np.ndarray], *, share: float = 0.02, far: float = 5.0, points: int = 3
) -> tuple[float, float] | None:
    """A panel's y-range without one arm's lone spike, or ``None`` where it needs none.

    ``arms`` holds each arm's drawn values, ``[edges, grid points]`` (its
    band's lower and upper edges). The bulk of the panel is the ``share``-th
    to ``(1 - share)``-th quantiles of all of them; a value more than
    ``far`` times the bulk's span beyond it is far off. The panel is clipped
    only when some values are far off and all of them lie in one arm, at
    ``points`` grid points or fewer: a spike of a point or two (a logged
    ratio whose denominator came near zero, say) would otherwise flatten
    every other curve of the panel to a line. The
    range is then that of every other value, padded by 5 %. Rare values in
    several arms (a sparse reward's returns) or a curve that rises far above
    the others over many points keep the full range.

    Examples:
        >>> flat = np.tile(np.linspace(0, 1, 50), (2, 1))
        >>> spike = flat.copy(); spike[:, 20] = 1000.0
        >>> spike_free_ylim([flat, spike])
        (-0.05, 1.05)
        >>> spike_free_ylim([spike, spike]) is None  # the same spike in two arms: a real value, kept
        True
    """
    values = [np.atleast_2d(np.asarray(a, float)) for a in arms]
    v = np.concatenate([a.ravel() for a in values]) if values else np.array([])
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    lo, hi = np.quantile(v, [share, 1.0 - share])
    span = hi - lo
    if span <= 0:
        return None
    near_lo, near_hi = lo - far * span, hi + far * span
    off = [np.any((a < near_lo) | (a > near_hi), axis=0) for a in values]  # per arm: grid points far off
    spiking = [n for n in (int(o.sum()) for o in off) if n]
    if len(spiking) != 1 or spiking[0] > points:
        return None
    kept = v[(v >= near_lo) & (v <= near_hi)]
    pad = 0.05 * (kept.max() - kept.min())
    return round(float(kept.min() - pad), 12), round(float(kept.max() + pad), 12)


def plot_runs(
    run_dirs: list[str | Path],
    out_png: str | Path,
    metrics: tuple[str, ...] = ("train/episode_return",),
    points: int = 50,
    max_frames: int | None = None,
    columns: int = 3,
) -> Path:
    """Mean and std band over the runs (seeds) sharing a label (env, estimator,
    resettable or not, random policy), one panel per metric (``columns`` per
    row), up to ``max_frames`` if given. The band is clipped to the seeds'
    lowest and highest value at each point, so that it never claims a value
    no seed logged (a success rate's band stays within [0, 1])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[Path]] = defaultdict(list)
    for d in map(Path, run_dirs):
        groups[_label(d)].append(d)
    cols = min(columns, len(metrics))
    rows = -(-len(metrics) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.6 * rows), squeeze=False)
    for ax in axes.flat[len(metrics) :]:
        ax.set_visible(False)
    # one colour per arm in every panel: matplotlib's 10-colour cycle, or tab20's 20 once more arms would repeat one
    many_arms = len(groups) > 10
    palette = list(plt.get_cmap("tab20").colors) if many_arms else [f"C{i}" for i in range(10)]
    colours = {label: palette[i % len(palette)] for i, label in enumerate(sorted(groups))}
    for ax, metric in zip(axes.flat, metrics):
        drawn: list[np.ndarray] = []  # each arm's band edges
        for label, dirs in sorted(groups.items()):
            curves = [c for c in (read_scalar(d, metric, max_frames) for d in dirs) if len(c)]
            if not curves:
                continue
            hi = min(c[-1, 0] for c in curves)
            lo = max(c[0, 0] for c in curves)
            grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
            ys = np.stack([np.interp(grid, c[:, 0], c[:, 1]) for c in curves])
            mean, std = ys.mean(0), ys.std(0)
            # the band clipped to what the seeds span at each point: a rate's band never leaves [0, 1]
            band_lo, band_hi = np.maximum(mean - std, ys.min(0)), np.minimum(mean + std, ys.max(0))
            # a long label on two lines, so that a panel's legend stays within the panel
            text = "\n".join(textwrap.wrap(f"{label} (n={len(curves)})", 80))
            ax.plot(grid, mean, label=text, color=colours[label])
            ax.fill_between(grid, band_lo, band_hi, alpha=0.25, color=colours[label])
            drawn.append(np.stack([band_lo, band_hi]))
        ax.set_xlabel("frames")
        ax.set_title(metric)
        ylim = spike_free_ylim(drawn)
        if ylim is not None:  # said in the title, so that nobody reads a clipped spike as the curve's top
            ax.set_ylim(*ylim)
            ax.set_title(f"{metric} (y clipped: one arm's spike)")
        ax.grid(alpha=0.3)
        if ax.lines and not many_arms:  # with several arms the legend covers part of a panel: let curves show through
            many = len(ax.lines) > 5
            ax.legend(fontsize=6 if many else 7, framealpha=0.35 if many else 0.8)
    if many_arms:  # one legend under the panels (a panel's would fill it): each arm's colour and its seeds
        from matplotlib.lines import Line2D

        labels = sorted(groups)
        handles = [Line2D([], [], color=colours[label]) for label in labels]
        texts = [f"{label} (n={len(groups[label])})" for label in labels]
        height = 0.2 * -(-len(labels) // 2) + 0.3  # inches: two columns of 8-point lines
        width, panels_height = fig.get_size_inches()
        fig.set_size_inches(width, panels_height + height)
        fig.legend(handles, texts, loc="lower center", ncol=2, fontsize=8, frameon=False)
        fig.tight_layout(rect=(0, height / (panels_height + height), 1, 1))
    else:
        fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def plot_run_pictures(
    run_dir: str | Path,
    env: str,
    metrics,
    *,
    estimator=None,
    layout_seed: int | None = 1,
    minigrid_obs: str = "pixels",
    title: str = "",
) -> list[Path]:
    """A finished run's pictures: ``curves.png`` (its exploration metrics, and
    the diagnostics of the intrinsic stream when it had an estimator) and, on
    a MiniGrid task with a fixed layout or on Montezuma, ``maps.png`` (visits
    and novelty per cell, from ``metrics.visits`` / ``metrics.binned``); on a
    robotics task, ``coverage.png`` (object and gripper positions)."""
    from .envs.factory import task_spec
    from .metrics import DIAGNOSTICS, exploration_metrics

    run_dir = Path(run_dir)
    names = exploration_curves([run_dir]) or (*exploration_metrics(env), *DIAGNOSTICS[:1])
    out = [plot_runs([run_dir], run_dir / "curves.png", metrics=names)]
    task = task_spec(env, minigrid_obs=minigrid_obs)
    if task.family == "minigrid" and layout_seed is not None:
        from .maps import plot_minigrid_maps

        out.append(
            plot_minigrid_maps(
                env,
                metrics.visits,
                run_dir / "maps.png",
                estimator=estimator,
                layout_seed=layout_seed,
                obs=minigrid_obs,
                title=title,
            )
        )
    elif env == "montezuma":
        from .maps import plot_montezuma_maps

        out.append(
            plot_montezuma_maps(
                metrics.binned,
                run_dir / "maps.png",
                estimator=estimator,
                last_frames=task.estimator_frames,
                title=title,
            )
        )
    elif task.family == "robotics":
        from .maps import plot_fetch_coverage

        out.append(
            plot_fetch_coverage(metrics.object_cells, metrics.gripper_cells, run_dir / "coverage.png", title=title)
        )
    return out


def load_run(run_dir: str | Path):
    """A run folder's config (``config.json``, as a :class:`PPOConfig`), its
    checkpoint (``checkpoint.pt``) and its estimator as last saved (``None``
    for arms without one), built the way the recipe builds it."""
    from .checkpoint import load_checkpoint
    from .config import PPOConfig
    from .envs.factory import make_env
    from .trainers.novelty import make_novelty

    run_dir = Path(run_dir)
    saved = json.loads((run_dir / "config.json").read_text())
    values = {f.name: saved[f.name] for f in dataclasses.fields(PPOConfig) if f.name in saved}
    if values.get("memory_probability") != "auto":
        # a fixed share never reads the rule; older runs recorded the then-default new_states beside one,
        # which the config now refuses as a rule without its adaptive share
        values.pop("memory_share_rule", None)
    cfg = PPOConfig(**values)
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    estimator = None
    if cfg.novelty != "none":
        env = make_env(cfg.env, **cfg.env_kwargs())
        novelty = make_novelty(cfg.novelty, env.observation_spec, cfg.task(), **cfg.estimator_kwargs())
        env.close()
        novelty.estimator.load_state_dict(ckpt["parts"]["estimator"])
        estimator = novelty.estimator
    return cfg, ckpt, estimator


def finished_estimators(folder: str | Path, frames: int) -> tuple[dict, list[str]]:
    """The final estimators of the ``seed*`` runs under ``folder`` (one method's runs), as
    :func:`load_run` builds them: ``{seed folder's name: (frames, estimator in eval mode)}`` of the
    runs whose checkpoint holds at least ``frames`` frames, and the names of the runs short of it.
    Raises ``FileNotFoundError`` where no run has a checkpoint and ``ValueError`` for a run without
    an estimator."""
    folder = Path(folder)
    runs = sorted(r for r in folder.glob("seed*") if (r / "checkpoint.pt").is_file())
    if not runs:
        raise FileNotFoundError(f"no run with a checkpoint under {folder}")
    done, short = {}, []
    for r in runs:
        cfg, ckpt, estimator = load_run(r)
        if estimator is None:
            raise ValueError(f"{r} ran without an estimator (novelty={cfg.novelty}): nothing to score with")
        n = int(ckpt["counters"]["frames"])
        if n < frames:
            short.append(r.name)
        else:
            done[r.name] = (n, estimator.eval())
    return done, short


def redraw_run_pictures(run_dir: str | Path) -> list[Path]:
    """:func:`plot_run_pictures` of a run folder from its ``config.json`` and
    ``checkpoint.pt`` (the metrics' visit counts and the estimator as last
    saved): the pictures of a run stopped early, or drawn again after a change
    of the plotting code."""
    from .metrics import ExplorationMetrics

    run_dir = Path(run_dir)
    cfg, ckpt, estimator = load_run(run_dir)
    metrics = ExplorationMetrics()
    metrics.load_state_dict(ckpt["parts"]["metrics"])
    return plot_config_pictures(run_dir, cfg, metrics, ckpt["counters"]["frames"], estimator=estimator)


def plot_config_pictures(run_dir: str | Path, cfg, metrics, frames: int, *, estimator=None) -> list[Path]:
    """:func:`plot_run_pictures` with the task settings (env, layout, MiniGrid view) of
    the run's :class:`~torchrl_adventurer.config.PPOConfig` and a title naming its env,
    estimator (and episodic bonus) and ``frames``: what a run draws when it ends and
    :func:`redraw_run_pictures` draws again."""
    episodic = "" if cfg.episodic == "none" else f" x episodic ({cfg.episodic})"
    return plot_run_pictures(
        run_dir,
        cfg.env,
        metrics,
        estimator=estimator,
        layout_seed=cfg.layout_seed,
        minigrid_obs=cfg.minigrid_obs,
        title=f"{cfg.env}, {cfg.novelty}{episodic}, {frames:,} frames",
    )
