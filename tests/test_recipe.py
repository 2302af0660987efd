"""Smoke runs of recipes/ppo_adventurer.py on real envs with tiny budgets."""

import copy
import functools
import json
import math
from pathlib import Path

import pytest
import torch
from conftest import load_script
from torchrl.envs.utils import RandomPolicy

from torchrl_adventurer.checkpoint import load_checkpoint
from torchrl_adventurer.collection import (
    ESTIMATOR_MODEL_ID,
    NoveltyCollector,
    make_collector,
    make_worker_env,
)
from torchrl_adventurer.config import parse_overrides
from torchrl_adventurer.envs.factory import ENV_NAMES, make_env, task_spec
from torchrl_adventurer.models import make_models
from torchrl_adventurer.novelty import NoveltyTrainer
from torchrl_adventurer.trainers import adventurer as trainer_module
from torchrl_adventurer.trainers import make_novelty

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "num_envs=2",
    "rollout_steps=32",
    "num_minibatches=2",
    "ppo_epochs=1",
    "progress=false",
    "pictures=false",  # the tests of the pictures turn them on (2-3 s of matplotlib a run)
    "novelty_minibatches=2",
    "obs_norm_warmup=16",
]
SMALL_NETS = 'novelty_kwargs={"latent_dim": 8, "hidden": 32, "channels": [8, 8, 8]}'


def _recipe():
    return trainer_module


def _run(tmp_path, *args):
    return _recipe().main([*TINY, f"output_dir={tmp_path}", SMALL_NETS, *args])


@pytest.mark.parametrize("env", [n for n in ENV_NAMES if task_spec(n).family != "minigrid"] + ["multiroom"])
def test_recipe_runs_on_every_env(env, tmp_path):
    out = _run(tmp_path, f"env={env}", "total_frames=128", "pictures=true")
    assert (out / "checkpoint.pt").is_file() and (out / "curves.png").is_file()
    family = task_spec(env).family
    picture = {"minigrid": "maps.png", "robotics": "coverage.png"}.get(
        family, "maps.png" if env == "montezuma" else None
    )
    assert sorted(p.name for p in out.glob("*.png")) == sorted(["curves.png", *([picture] if picture else [])])
    returns = (out / "csv" / "scalars" / "novelty" / "L_G_mean.csv").read_text().splitlines()
    assert len(returns) == 2  # two batches of 64 frames
    assert json.loads((out / "config.json").read_text())["env"] == env
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["counters"]["frames"] == 128 and "estimator" in ckpt["parts"]
    # the seconds of each phase of a batch: the estimator's arms run them all but E3B's embedding
    timing = out / "csv" / "scalars" / "time"
    seconds = {
        f.stem[:-2]: [float(r.split(",")[1]) for r in f.read_text().splitlines()] for f in timing.glob("*_s.csv")
    }
    assert set(seconds) == {"collect", "metrics", "score", "normalise", "gae", "ppo", "estimator", "sync", "update"}
    assert all(len(v) == 2 and min(v) >= 0 for v in seconds.values())
    (f1, s1), (f2, s2) = [tuple(map(float, r.split(",")[:2])) for r in (timing / "sps.csv").read_text().splitlines()]
    wall = f2 / s2 - f1 / s1  # the second batch's wall time, from the cumulative SPS
    assert sum(v[1] for k, v in seconds.items() if k != "update") <= wall + 1e-6  # no phase counted twice
    assert sum(v[1] for k, v in seconds.items() if k not in ("update", "collect")) <= seconds["update"][1] + 1e-6


def test_a_phase_timer_names_its_phases():
    from torchrl_adventurer.trainers.timing import PhaseTimer

    timer = PhaseTimer()
    with pytest.raises(ValueError, match="unknown phase 'learn'; the phases are collect, metrics"):
        with timer("learn"):
            pass
    timer.add("collect", 0.5)
    timer.add("collect", 0.25)
    assert timer.pop() == {"time/collect_s": 0.75} and timer.pop() == {}


def test_recipe_trains_on_minigrids_symbolic_view(tmp_path):
    """``minigrid_obs=symbolic``: the policy's trunk, the BiGAN and the episodic bonus size themselves
    from the 20 x 7 x 7 planes, and the maps score the symbolic views."""
    out = _run(tmp_path, "env=multiroom", "minigrid_obs=symbolic", "episodic=product", "total_frames=128")
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["counters"]["frames"] == 128 and not list(out.glob("*.png"))  # pictures=false
    from torchrl_adventurer.plotting import redraw_run_pictures

    # drawn afterwards from the checkpoint, the maps score the symbolic views the estimator was trained on
    assert sorted(p.name for p in redraw_run_pictures(out)) == ["curves.png", "maps.png"]
    first_conv = next(v for k, v in ckpt["parts"]["actor"].items() if k.endswith("weight") and v.dim() == 4)
    assert first_conv.shape[1] == 20  # the trunk reads the 20 planes
    assert json.loads((out / "config.json").read_text())["minigrid_obs"] == "symbolic"
    rows = (out / "csv" / "scalars" / "novelty" / "L_G_mean.csv").read_text().splitlines()
    assert len(rows) == 2 and all(math.isfinite(float(r.split(",")[1])) for r in rows)


def test_plain_ppo_and_resume_continue_the_curves(tmp_path):
    out = _run(
        tmp_path, "env=fetch_pick_and_place", "novelty=none", "total_frames=128", "checkpoint_every=1", "eval_every=1"
    )
    evals = (out / "csv" / "scalars" / "eval" / "episode_length.csv").read_text().splitlines()
    assert [float(r.split(",")[1]) for r in evals] == [50.0, 50.0]  # Fetch episodes last 50 steps
    assert (out / "csv" / "scalars" / "eval" / "success.csv").is_file()
    sps = out / "csv" / "scalars" / "time" / "sps.csv"
    assert [r.split(",")[0] for r in sps.read_text().splitlines()] == ["64", "128"]
    _run(tmp_path, "env=fetch_pick_and_place", "novelty=none", "total_frames=256", f"resume={out / 'checkpoint.pt'}")
    assert [r.split(",")[0] for r in sps.read_text().splitlines()] == ["64", "128", "192", "256"]
    starts = json.loads((out / "run_info.json").read_text())["starts"]  # the code of each start, for the grids' record
    assert [s["resumed"] for s in starts] == [False, True] and all(len(s["git_commit"]) == 40 for s in starts)
    assert load_checkpoint(out / "checkpoint.pt")["counters"]["frames"] == 256
    with pytest.raises(ValueError, match="already"):
        _run(
            tmp_path, "env=fetch_pick_and_place", "novelty=none", "total_frames=256", f"resume={out / 'checkpoint.pt'}"
        )


def test_plot_curves_script_draws_the_exploration_curves_of_several_runs(tmp_path, monkeypatch):
    import matplotlib.figure

    from torchrl_adventurer.plotting import read_scalar

    a = _run(tmp_path / "a", "env=fetch_pick_and_place", "total_frames=128", "seed=0")  # pictures=false
    b = _run(tmp_path / "b", "env=fetch_pick_and_place", "total_frames=128", "seed=1", "pictures=true")
    mod = load_script("recipes/plot_curves.py")
    figures, savefig = [], matplotlib.figure.Figure.savefig
    monkeypatch.setattr(
        matplotlib.figure.Figure, "savefig", lambda self, *x, **k: figures.append(self) or savefig(self, *x, **k)
    )
    assert not list(a.glob("*.png")) and (b / "coverage.png").is_file()
    mod.main([str(a), str(b), "--out", str(tmp_path / "curves.png"), "--pictures"])
    curves = figures[0]
    titles = [ax.get_title() for ax in curves.axes if ax.get_visible()]
    # the task's exploration metrics, then the intrinsic stream's diagnostics, each only where logged
    assert (
        titles[:3] == ["train/object_moved_rate", "train/object_cells", "train/success_rate"]
        and "eval/success" not in titles
    )
    assert {
        "train/entropy",
        "novelty/mean",
        "novelty/intrinsic_reward_mean",
        "novelty/intrinsic_reward_std",
        "novelty/familiarity_drop",
    } <= set(titles)
    (line,) = curves.axes[titles.index("novelty/mean")].get_lines()  # both seeds are one arm: their mean
    mean = (read_scalar(a, "novelty/mean")[:, 1] + read_scalar(b, "novelty/mean")[:, 1]) / 2
    assert line.get_ydata()[[0, -1]] == pytest.approx(mean[[0, -1]])
    assert (a / "coverage.png").is_file() and len(
        figures
    ) == 5  # --pictures drew each run's curves and coverage from its checkpoint


def test_multi_collector_recipe_runs(tmp_path, monkeypatch):
    """collector=multi: each batch comes [num_envs, T], its novelty scored in the workers (there before the
    learner scores) with the estimator the learner has now, and its actions drawn with the learner's policy:
    the weights of each update reached the workers before the next batch."""
    seen = []
    learn = trainer_module.AdventurerTrainer.learn

    def checked_learn(self, batch):
        est = self.novelty.estimator
        states = self.novelty.visited_states(batch)
        entry = {
            "shape": tuple(batch.shape),
            "scored_in_workers": ("next", "novelty") in batch.keys(True),
            "state": copy.deepcopy(est.state_dict()),
        }
        if entry["scored_in_workers"]:
            entry["novelty"] = batch["next", "novelty"].reshape(-1).clone()
            entry["score_now"] = est.score(states)
            if seen:  # what the estimator of the previous batch would have scored
                now = copy.deepcopy(est.state_dict())
                est.load_state_dict(seen[0]["state"])
                entry["score_before"] = est.score(states)
                est.load_state_dict(now)
        entry["log_prob"] = (batch["action_log_prob"].clone(), _log_prob(self.actor, batch))
        seen.append(entry)
        return learn(self, batch)

    monkeypatch.setattr(trainer_module.AdventurerTrainer, "learn", checked_learn)
    out = _run(tmp_path, "env=montezuma", "collector=multi", "num_workers=2", "total_frames=128")
    assert load_checkpoint(out / "checkpoint.pt")["counters"]["frames"] == 128
    assert [e["shape"] for e in seen] == [(2, 32), (2, 32)]  # one env per worker, laid out [num_envs, T]
    assert all(e["scored_in_workers"] for e in seen)
    for e in seen:
        torch.testing.assert_close(e["novelty"], e["score_now"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(*e["log_prob"], rtol=1e-4, atol=1e-4)
    # the first update moved the estimator, so the second batch's scores say which version scored them
    assert any(not torch.equal(v, seen[1]["state"][k]) for k, v in seen[0]["state"].items())
    assert not torch.allclose(seen[1]["novelty"], seen[1]["score_before"], rtol=1e-4, atol=1e-5)


def _log_prob(actor, batch):
    with torch.no_grad():
        return actor.get_dist(batch.exclude("action_log_prob").clone()).log_prob(batch["action"])


@pytest.mark.parametrize("start_method", ["spawn", "fork"])
def test_multi_collector_workers_use_the_trainers_estimator_and_policy(start_method, monkeypatch):
    """The estimator reaches the workers through TorchRL's weight-sync scheme, under either start method."""
    from torchrl_adventurer import collection

    schemes = []
    monkeypatch.setattr(
        collection,
        "MultiSyncCollector",
        functools.partial(
            lambda cls, *a, **k: schemes.append(k["weight_sync_schemes"]) or cls(*a, **k), collection.MultiSyncCollector
        ),
    )
    cfg = parse_overrides([*TINY, "env=montezuma", "collector=multi", "num_workers=2", "total_frames=192", SMALL_NETS])
    env = make_env(cfg.env)
    actor = make_models(env.observation_spec, env.action_spec, image_key="pixels").actor
    novelty = make_novelty(cfg.novelty, env.observation_spec, task_spec(cfg.env), **cfg.estimator_kwargs())
    trainer = NoveltyTrainer(novelty.estimator)
    env_fn = functools.partial(make_worker_env, name=cfg.env, num_envs=1, novelty=novelty)
    collector = make_collector(
        env_fn,
        actor,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.total_frames,
        num_workers=2,
        novelty=novelty,
        start_method=start_method,
    )
    (schemes,) = schemes  # both wait longer than TorchRL's 10 s for a loaded machine's workers
    assert set(schemes) == {"policy", ESTIMATOR_MODEL_ID}
    assert {t.timeout for s in schemes.values() for t in s.sender_transports.values()} == {
        collection.MP_WEIGHT_SYNC_TIMEOUT_S
    }
    try:
        for i, batch in enumerate(collector):  # noqa: B007 (i is checked after the loop)
            assert batch.shape == (2, 32)  # one env per worker, still laid out [num_envs, T]
            states = novelty.visited_states(batch)
            torch.testing.assert_close(
                batch["next", "novelty"].reshape(-1), novelty.estimator.score(states), rtol=1e-4, atol=1e-5
            )
            before = novelty.estimator.score(states)
            trainer.step(states)  # the trainer's update, in the main process
            assert not torch.allclose(before, novelty.estimator.score(states))  # it changed the scores
            # the batch was collected with the trainer's latest policy weights
            torch.testing.assert_close(batch["action_log_prob"], _log_prob(actor, batch), rtol=1e-4, atol=1e-4)
            with torch.no_grad():
                for p in actor.parameters():
                    p.add_(0.05 * torch.randn_like(p))
            assert not torch.allclose(batch["action_log_prob"], _log_prob(actor, batch), atol=1e-3)
            collector.update_policy_weights_()  # what the recipe does after each PPO update
    finally:
        collector.shutdown()
    assert i == 2


def test_the_workers_collector_exposes_its_envs_estimator_for_weight_sync():
    env = make_env("multiroom")
    novelty = make_novelty(
        "rnd", env.observation_spec, task_spec("multiroom"), latent_dim=8, hidden=8, channels=(8, 8, 8)
    )
    for memory_size in (None, 4):  # the resettable premise puts a transform after the novelty
        worker = make_worker_env(0, "multiroom", num_envs=1, novelty=novelty, memory_size=memory_size)
        collector = NoveltyCollector(worker, RandomPolicy(worker.full_action_spec), frames_per_batch=8, total_frames=8)
        assert getattr(collector, ESTIMATOR_MODEL_ID) is novelty.estimator
        collector.shutdown()
    plain = NoveltyCollector(
        make_worker_env(0, "multiroom", num_envs=1),
        RandomPolicy(worker.full_action_spec),
        frames_per_batch=8,
        total_frames=8,
    )
    with pytest.raises(AttributeError, match="no NoveltyTransform"):
        plain.estimator
    plain.shutdown()


def test_bad_config_values_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown config key 'evn'"):
        parse_overrides(["evn=montezuma"])
    with pytest.raises(ValueError, match="novelty='bogus'"):
        parse_overrides(["novelty=bogus"])
    with pytest.raises(ValueError, match="collector"):
        parse_overrides(["collector=threads"])
    with pytest.raises(ValueError, match="multiple of num_workers"):
        parse_overrides(["collector=multi", "num_envs=3", "num_workers=2"])
    with pytest.raises(FileNotFoundError):
        load_checkpoint("/nonexistent/checkpoint.pt")
    with pytest.raises(ValueError, match="'extra' is now 'novelty_kwargs'"):
        parse_overrides(['extra={"latent_dim": 8}'])
    assert parse_overrides(["layout_seed=none", "max_episode_steps=none"]).layout_seed is None
    with pytest.raises(ValueError, match="layout_seed must be >= 0, or none"):
        parse_overrides(["layout_seed=-1"])
    with pytest.raises(ValueError, match="multiple of num_collectors"):
        parse_overrides(["collector=ray", "num_envs=3", "num_collectors=2"])
    with pytest.raises(ValueError, match="resettable=true with collector=ray .* num_workers_per_collector=1"):
        parse_overrides(["collector=ray", "resettable=true", "num_workers_per_collector=2", "num_envs=8"])
    with pytest.raises(ValueError, match="ray_address and num_workers_per_collector are collector=ray keys"):
        parse_overrides(["ray_address=auto"])
    with pytest.raises(ValueError, match=r"mp_start_method is a collector=multi \(or async\) key"):
        parse_overrides(["mp_start_method=spawn"])
    assert parse_overrides(["collector=ray", "resettable=true"]).resettable  # worker-side scoring on Ray


def test_a_checkpoint_of_another_task_is_refused_naming_the_difference(tmp_path):
    out = _run(tmp_path / "mz", "env=montezuma", "total_frames=64")
    with pytest.raises(
        ValueError,
        match="does not fit this run: env is 'montezuma' there, 'fetch_pick_and_place' here; observation_shape is",
    ):
        _run(tmp_path / "fetch", "env=fetch_pick_and_place", "total_frames=128", f"resume={out / 'checkpoint.pt'}")


ESTIMATOR_BUILT = {  # name -> the class it builds and its BiGAN score weight alpha (None: no alpha)
    "bigan_lg": ("BiGANNovelty", 1.0),
    "bigan_ld": ("BiGANNovelty", 0.0),
    "rnd": ("RNDNovelty", None),
    "vae": ("VAENovelty", None),
    "gaex": ("GAEXNovelty", None),
}


@pytest.mark.parametrize("novelty", list(ESTIMATOR_BUILT))
def test_recipe_swaps_estimators_by_name(novelty, tmp_path, monkeypatch):
    """novelty=NAME builds that estimator, with novelty_kwargs reaching it, and trains and logs it."""
    from torchrl_adventurer.novelty import make_estimator

    built = []
    monkeypatch.setattr(
        trainer_module, "make_novelty", lambda *a, **k: built.append(make_novelty(*a, **k)) or built[-1]
    )
    out = _run(tmp_path, "env=montezuma", f"novelty={novelty}", "total_frames=128")
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["run"]["novelty"] == novelty and ckpt["counters"]["frames"] == 128
    (transform,) = built
    est, (cls, alpha) = transform.estimator, ESTIMATOR_BUILT[novelty]
    assert type(est).__name__ == cls and getattr(est, "alpha", None) == alpha
    assert est.observation_shape == (1, 84, 84) and transform.last_frames == 1  # Atari: the newest frame
    # SMALL_NETS reached it: its checkpointed weights fit an estimator of those sizes, not one of the defaults
    small = make_estimator(novelty, (1, 84, 84), latent_dim=8, hidden=32, channels=(8, 8, 8))
    small.load_state_dict(ckpt["parts"]["estimator"])
    with pytest.raises(RuntimeError, match="size mismatch"):
        make_estimator(novelty, (1, 84, 84)).load_state_dict(ckpt["parts"]["estimator"])
    frames = torch.randint(0, 256, (4, 1, 84, 84), dtype=torch.uint8)
    torch.testing.assert_close(small.score(frames), est.score(frames))  # the trained weights, as checkpointed
    rows = [
        [float(v) for v in r.split(",")] for r in (out / "csv" / "scalars" / "novelty" / "mean.csv").read_text().split()
    ]
    assert [f for f, _ in rows] == [64.0, 128.0] and all(math.isfinite(b) for _, b in rows)


def _logged(out: Path, metric: str) -> list[tuple[float, float]]:
    rows = (out / "csv" / "scalars" / f"{metric}.csv").read_text().splitlines()
    return [(float(a), float(b)) for a, b in (r.split(",") for r in rows)]


def test_recipe_with_rnd_reward_normalisation(tmp_path):
    """intrinsic_norm=rnd: r_i = B / sigma(R_i), positive, with sigma over every frame's discounted return."""
    out = _run(tmp_path, "env=fetch_pick_and_place", "novelty=rnd", "intrinsic_norm=rnd", "total_frames=128")
    norm = load_checkpoint(out / "checkpoint.pt")["parts"]["reward_norm"]
    assert norm["filter_state"].shape == (2,) and (norm["filter_state"] > 0).all()  # one return per env
    assert float(norm["count"]) == 128 and not bool(norm["frozen"])  # every frame of both batches, once
    novelty, r_i = _logged(out, "novelty/mean"), _logged(out, "novelty/intrinsic_reward_mean")
    assert [f for f, _ in r_i] == [f for f, _ in novelty] == [64.0, 128.0]
    assert all(math.isfinite(v) and v > 0 for _, v in novelty + r_i)
    assert [v for _, v in _logged(out, "novelty/intrinsic_reward_negative")] == [0.0, 0.0]
    # the last batch was divided by the statistics the checkpoint holds (no mean shift, unlike Eq. 5)
    assert r_i[-1][1] == pytest.approx(novelty[-1][1] / math.sqrt(float(norm["return_var"])), rel=1e-4)


@pytest.mark.parametrize(
    "env, collector, probability",
    [("fetch_pick_and_place", "single", 1.0), ("montezuma", "multi", 1.0), ("fetch_pick_and_place", "single", 0.0)],
)
def test_resettable_recipe_starts_episodes_from_memory(env, collector, probability, tmp_path):
    out = _run(
        tmp_path,
        f"env={env}",
        f"collector={collector}",
        "num_workers=2",
        "resettable=true",
        "memory_size=4",
        "max_episode_steps=10",
        "rollout_steps=16",
        "total_frames=128",
        f"memory_probability={probability}",
    )
    rows = (out / "csv" / "scalars" / "train" / "episodes_from_memory.csv").read_text().splitlines()
    fractions = [float(r.split(",")[1]) for r in rows]
    assert fractions[0] == 0.0  # first epoch: plain resets
    if probability:
        assert max(fractions[1:]) > 0.5  # later epochs: episodes start from the memory
    else:  # memory_probability=0: the memory fills, and no episode starts from it
        assert len(fractions) > 1 and not any(fractions)
    rows = (out / "csv" / "scalars" / "train" / "frames_from_memory.csv").read_text().splitlines()
    frames = [float(r.split(",")[1]) for r in rows]
    assert frames[0] == 0.0 and all(0.0 <= f <= 1.0 for f in frames)  # the share of each batch's steps
    assert (max(frames[1:]) > 0.0) == bool(probability)
    assert (out / "csv" / "scalars" / "novelty" / "memory_max.csv").is_file()


@pytest.mark.parametrize("ranking", ["novelty", "uniform"])
def test_random_policy_with_the_premise_trains_only_the_estimator(ranking, tmp_path):
    """policy=random + resettable=true: the control for the premise. Episodes start from the memory, the estimator
    that ranks its states trains on every batch, and the policy stays as it was built (one batch or two: the
    same actor, a different estimator); no PPO loss is logged."""
    args = ("env=fetch_pick_and_place", "policy=random", "resettable=true", "memory_size=4", "max_episode_steps=10")
    args = (*args, f"memory_ranking={ranking}")
    one = _run(tmp_path / "one", *args, "total_frames=64")
    two = _run(tmp_path / "two", *args, "total_frames=128")
    cfg = json.loads((two / "config.json").read_text())
    steps = float(cfg["novelty_epochs"] * cfg["novelty_minibatches"])  # the estimator's steps per batch
    assert [v for _, v in _logged(two, "novelty/steps")] == [steps, steps]
    assert [f for f, v in _logged(two, "train/episodes_from_memory") if v > 0] == [128.0]  # from the 2nd epoch
    assert not (two / "csv" / "scalars" / "train" / "loss_objective.csv").exists()
    a, b = (load_checkpoint(out / "checkpoint.pt")["parts"] for out in (one, two))
    assert all(torch.equal(a["actor"][k], b["actor"][k]) for k in a["actor"])
    assert not all(torch.equal(a["estimator"][k], b["estimator"][k]) for k in a["estimator"])


def test_recipe_command_line_help_and_bad_keys():
    import dataclasses
    import subprocess
    import sys

    from torchrl_adventurer.config import PPOConfig

    script = [sys.executable, "recipes/ppo_adventurer.py"]
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([*script, "--help"], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0
    listed = {line.split("=", 1)[0].strip() for line in out.stdout.splitlines()[1:] if line.startswith("  ")}
    assert listed == {f.name for f in dataclasses.fields(PPOConfig)}
    assert [line for line in out.stdout.splitlines() if not line.startswith(" ")][1:] == [
        "env:",
        "collector:",
        "novelty:",
        "ppo:",
        "logging:",
    ]
    assert "  policy='ppo'  (ppo | random)  ``random``: a uniform-random policy" in out.stdout  # default, type and doc
    bad = subprocess.run([*script, "evn=montezuma"], cwd=root, capture_output=True, text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().splitlines() == [bad.stderr.strip()] and "unknown config key 'evn'" in bad.stderr


def test_a_diverging_estimator_does_not_end_the_run(tmp_path, monkeypatch):
    """novelty_lr=1e10 makes every estimator update non-finite: each is rolled
    back and counted, the run completes, and every intrinsic reward that
    reaches DualGAE is finite; with novelty_max_failures=2 the run stops with
    an error that says why."""
    from torchrl_adventurer.novelty import NonFiniteUpdate

    recipe = _recipe()
    seen = []

    class CheckedDualGAE(recipe.DualGAE):
        def forward(self, tensordict, *args, **kwargs):
            seen.append(bool(torch.isfinite(tensordict["next", "intrinsic_reward"]).all()))
            return super().forward(tensordict, *args, **kwargs)

    monkeypatch.setattr(recipe, "DualGAE", CheckedDualGAE)
    out = recipe.main(
        [
            *TINY,
            f"output_dir={tmp_path / 'run'}",
            SMALL_NETS,
            "env=multiroom",
            "novelty_lr=1e10",
            "novelty_max_failures=1000",
            "total_frames=192",
        ]
    )
    rows = (out / "csv" / "scalars" / "novelty" / "skipped_updates.csv").read_text().splitlines()
    assert [float(r.split(",")[1]) for r in rows] == [
        1.0,
        1.0,
        1.0,
    ]  # every batch's update rolled back, and the run went on
    assert load_checkpoint(out / "checkpoint.pt")["counters"]["frames"] == 192
    assert seen == [True] * 3
    with pytest.raises(NonFiniteUpdate, match="2 estimator updates in a row were rolled back"):
        recipe.main(
            [
                *TINY,
                f"output_dir={tmp_path / 'stop'}",
                SMALL_NETS,
                "env=multiroom",
                "novelty_lr=1e10",
                "novelty_max_failures=2",
                "total_frames=192",
            ]
        )


def test_recipe_logs_to_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = _run(tmp_path, "env=multiroom", "novelty=rnd", "total_frames=128", "logger=tensorboard")
    events = EventAccumulator(str(next(out.rglob("events.out.tfevents.*")).parent))
    events.Reload()
    assert [e.step for e in events.Scalars("novelty/mean")] == [64, 128]
    assert "train/cells_visited" in events.Tags()["scalars"]


def test_recipe_logs_to_wandb_offline(tmp_path):
    import os
    import subprocess
    import sys

    run = subprocess.run(
        [
            sys.executable,
            "recipes/ppo_adventurer.py",
            *TINY,
            SMALL_NETS,
            "env=multiroom",
            "novelty=rnd",
            "total_frames=128",
            "logger=wandb",
            f"output_dir={tmp_path}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"},
    )
    assert run.returncode == 0, run.stderr[-3000:]
    records = list(tmp_path.glob("wandb/offline-run-*/run-*.wandb"))
    assert len(records) == 1
    data = records[0].read_bytes()
    assert b"novelty/mean" in data and b"train/cells_visited" in data  # the scalars went into the offline run


def test_an_ensemble_with_the_episodic_bonus_runs_and_checkpoints_its_parts(tmp_path):
    members = (
        '{"members_kwargs": {"bigan": {"latent_dim": 8, "hidden": 32, "channels": [8, 8, 8]}, '
        '"rnd": {"latent_dim": 8, "hidden": 32}}}'
    )
    out = _run(
        tmp_path, "env=multiroom", "novelty=bigan+rnd", "episodic=sum", f"novelty_kwargs={members}", "total_frames=128"
    )
    scalars = out / "csv" / "scalars" / "novelty"
    episodic = [float(r.split(",")[1]) for r in (scalars / "episodic_mean.csv").read_text().splitlines()]
    assert len(episodic) == 2 and all(b > 0 for b in episodic)
    assert (scalars / "rnd_L_G_mean.csv").is_file() is False and (scalars / "bigan_L_G_mean.csv").is_file()
    parts = load_checkpoint(out / "checkpoint.pt")["parts"]
    assert int(parts["combined_novelty"]["count"]) == 128  # the sum's running means saw both batches
    assert {k.split(".")[1] for k in parts["estimator"] if k.startswith("members.")} == {"bigan", "rnd"}


def test_a_scale_standardised_ensemble_takes_the_episodic_product(tmp_path):
    members = (
        '{"standardize": "scale", "members_kwargs": {"bigan": {"latent_dim": 8, "hidden": 32, "channels": [8, 8, 8]}, '
        '"rnd": {"latent_dim": 8, "hidden": 32}}}'
    )
    out = _run(
        tmp_path,
        "env=multiroom",
        "novelty=bigan+rnd",
        "episodic=product",
        f"novelty_kwargs={members}",
        "intrinsic_norm=rnd",
        "total_frames=128",
    )
    negative = (out / "csv" / "scalars" / "novelty" / "intrinsic_reward_negative.csv").read_text().splitlines()
    # uncentred and under RND's normaliser (which divides without centring), no step's intrinsic reward is negative
    assert [float(r.split(",")[1]) for r in negative] == [0.0, 0.0]


def test_e3b_inverse_dynamics_embedding_trains_and_checkpoints(tmp_path):
    out = _run(
        tmp_path,
        "env=multiroom",
        "novelty=rnd",
        "episodic=product",
        "episodic_embedding=inverse_dynamics",
        "total_frames=128",
    )
    scalars = out / "csv" / "scalars"
    losses = [
        float(r.split(",")[1]) for r in (scalars / "episodic" / "loss_inverse_dynamics.csv").read_text().splitlines()
    ]
    assert len(losses) == 2 and all(0 < v < 10 for v in losses)  # cross-entropy over MiniGrid's 7 actions
    parts = load_checkpoint(out / "checkpoint.pt")["parts"]
    assert any(k.startswith("encoder.") for k in parts["embedding"]) and parts["embedding_optim"]["state"]
    # resumed, the embedding comes back as it was saved
    resumed = trainer_module.AdventurerTrainer(
        parse_overrides(
            [
                *TINY,
                SMALL_NETS,
                "env=multiroom",
                "novelty=rnd",
                "episodic=product",
                "episodic_embedding=inverse_dynamics",
                "total_frames=256",
                f"output_dir={tmp_path / 'again'}",
                f"resume={out / 'checkpoint.pt'}",
            ]
        )
    )
    try:
        for k, v in resumed.embedding.state_dict().items():
            assert torch.equal(v, parts["embedding"][k]), k
    finally:
        resumed.shutdown()


def _scalars(out: Path) -> dict[str, str]:
    root = out / "csv" / "scalars"
    names = {str(f.relative_to(root)): f for f in sorted(root.rglob("*.csv"))}
    return {n: f.read_text() for n, f in names.items() if not n.startswith("time/")}  # time/: wall-clock


def test_a_seed_repeats_its_run_exactly_on_one_machine_and_thread_count(tmp_path):
    # what docs/recipe.md#reproducibility promises: the same seed, code, machine and thread count log the
    # same numbers, through the estimator, the normaliser, sampled actions and restores from the memory
    args = ("env=montezuma", "resettable=true", "memory_size=4", "max_episode_steps=10", "rollout_steps=16")
    args = (*args, "total_frames=64", "seed=3")
    first, again = _scalars(_run(tmp_path / "a", *args)), _scalars(_run(tmp_path / "b", *args))
    from_memory = [float(r.split(",")[1]) for r in first["train/episodes_from_memory.csv"].splitlines()]
    assert max(from_memory) > 0 and "novelty/mean.csv" in first  # restores from the memory happened
    assert first == again
    other = _scalars(_run(tmp_path / "c", *args[:-1], "seed=4"))
    assert other["novelty/mean.csv"] != first["novelty/mean.csv"]  # and the seed is what names it


@pytest.mark.parametrize("rule", ["new_states", "success_gap", "start_success"])
def test_an_adaptive_reset_share_runs_and_goes_into_the_checkpoint(rule, tmp_path):
    args = ("env=multiroom", "resettable=true", "memory_probability=auto", f"memory_share_rule={rule}")
    out = _run(tmp_path, *args, "total_frames=192", "max_episode_steps=16")
    share = load_checkpoint(out / "checkpoint.pt")["parts"]["reset_share"]
    assert share["rule"] == rule
    assert 0.1 <= share["probability"] <= 0.9 and share["probability"] != 0.5  # two epochs ended: it moved


def test_policy_obs_norm_folds_each_batch_in_after_the_update(tmp_path):
    from torchrl_adventurer.models import observation_norms

    trainer = trainer_module.AdventurerTrainer(
        parse_overrides(
            [*TINY, "env=fetch_pick_and_place", "policy_obs_norm=true", "total_frames=128", f"output_dir={tmp_path}"]
        )
    )
    try:
        (norm,) = observation_norms(trainer.actor)
        batches = []
        for batch in trainer.collector:
            assert int(norm.count) == 64 * len(batches)  # collected with the statistics of the batches before
            trainer.learn(batch)
            batches.append(batch["observation"].reshape(-1, batch["observation"].shape[-1]))
        seen = torch.cat(batches)
        assert int(norm.count) == 128 and torch.allclose(norm.mean, seen.mean(0), atol=1e-5)
    finally:
        trainer.shutdown()


def test_policy_obs_norm_statistics_reach_the_multi_collectors_workers():
    """The normaliser's statistics are buffers of the policy: the weight sync carries them, so each batch from
    the worker processes was collected with the learner's latest statistics."""
    from torchrl_adventurer.models import observation_norms

    env = make_env("fetch_pick_and_place")
    actor = make_models(env.observation_spec, env.action_spec, image_key=None, obs_norm=True).actor
    env.close()
    (norm,) = observation_norms(actor)
    env_fn = functools.partial(make_worker_env, name="fetch_pick_and_place", num_envs=1)
    collector = make_collector(env_fn, actor, frames_per_batch=64, total_frames=128, num_workers=2)
    try:
        for i, batch in enumerate(collector):  # noqa: B007 (i is checked after the loop)
            torch.testing.assert_close(batch["action_log_prob"], _log_prob(actor, batch), rtol=1e-4, atol=1e-4)
            norm.update(batch["observation"])  # what the trainer does after each PPO update
            assert not torch.allclose(batch["action_log_prob"], _log_prob(actor, batch), atol=1e-3)
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    assert i == 1 and int(norm.count) == 128


def test_explore_from_memory_on_a_real_collector_plays_only_the_memory_episodes_at_random():
    from tensordict.nn import TensorDictModule

    env = make_env("multiroom")
    novelty = make_novelty(
        "rnd", env.observation_spec, task_spec("multiroom"), latent_dim=8, hidden=8, channels=(8, 8, 8)
    )
    env_fn = functools.partial(
        make_worker_env,
        name="multiroom",
        num_envs=2,
        novelty=novelty,
        memory_size=4,
        epoch_length=32,
        memory_probability=0.5,
        max_episode_steps=8,
    )
    forward = TensorDictModule(  # always action 2 (forward): a policy whose actions are known
        lambda px: torch.full(px.shape[:-3], 2, dtype=torch.long), in_keys=["pixels"], out_keys=["action"]
    )
    collector = make_collector(env_fn, forward, frames_per_batch=64, total_frames=256, explore_from_memory=True)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    flags = torch.cat([b["reset_from_memory"].reshape(-1) for b in batches])
    actions = torch.cat([b["action"].reshape(-1) for b in batches])
    assert 0 < flags.sum() < flags.numel()  # both kinds of episode were played
    assert (actions[~flags] == 2).all()  # from the env's start: the policy's own
    assert (actions[flags] != 2).float().mean() > 0.7  # from memory: uniform over 7 actions (6/7 not forward)
    with pytest.raises(ValueError, match="explore_from_memory runs in one process"):
        make_collector(env_fn, forward, frames_per_batch=64, total_frames=256, num_workers=2, explore_from_memory=True)


def test_memory_policy_random_trains_ppo_on_the_episodes_from_the_envs_start_only(tmp_path, monkeypatch):
    flags, trained = [], []
    learn, update = trainer_module.AdventurerTrainer.learn, trainer_module.ppo_update

    def recording_learn(self, batch):
        flags.append(batch["reset_from_memory"].reshape(-1).clone())
        return learn(self, batch)

    def recording_update(loss_fn, optim, batch, **kwargs):
        trained.append(batch["reset_from_memory"].reshape(-1).clone())
        return update(loss_fn, optim, batch, **kwargs)

    monkeypatch.setattr(trainer_module.AdventurerTrainer, "learn", recording_learn)
    monkeypatch.setattr(trainer_module, "ppo_update", recording_update)
    args = ("env=multiroom", "resettable=true", "memory_policy=random", "memory_probability=0.5", "memory_size=4")
    _run(tmp_path, *args, "rollout_steps=16", "max_episode_steps=4", "total_frames=128")
    assert len(flags) == len(trained) == 4 and any(f.any() for f in flags)  # some episodes came from memory
    for seen, own in zip(flags, trained, strict=True):
        assert not own.any() and own.numel() == int((~seen).sum())  # PPO took exactly the env-start steps
