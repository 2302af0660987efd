"""The recipe wires the config into the parts it builds: the advantage's
discounts and weight, the estimator class, a PPO update that moves the
networks, and one weight sync per iteration that the workers act on."""

import contextlib
import warnings

import pytest
import torch
from test_recipe import SMALL_NETS, TINY
from test_resume import _catch

from torchrl_adventurer.config import parse_overrides
from torchrl_adventurer.models import ImageTrunk
from torchrl_adventurer.novelty import BiGANNovelty, GAEXNovelty, RNDNovelty, VAENovelty
from torchrl_adventurer.novelty.base import cpu_computes_bfloat16
from torchrl_adventurer.trainers import AdventurerTrainer
from torchrl_adventurer.trainers import adventurer as trainer_module


def _main(recipe, tmp_path, *args):
    return recipe.main([*TINY, SMALL_NETS, f"output_dir={tmp_path}", *args])


@pytest.mark.parametrize("novelty, beta", [("rnd", 0.37), ("none", 0.0)])
def test_the_configs_discounts_and_beta_reach_dual_gae(novelty, beta, tmp_path, monkeypatch):
    recipe = trainer_module
    caught: dict[str, list] = {}
    _catch(monkeypatch, recipe, "DualGAE", caught)
    _main(
        recipe,
        tmp_path,
        "env=multiroom",
        f"novelty={novelty}",
        "gamma_ext=0.91",
        "gamma_int=0.97",
        "lmbda=0.83",
        "beta=0.37",
        "total_frames=64",
    )
    (gae,) = caught["DualGAE"]
    assert (float(gae.gamma_ext), float(gae.gamma_int), float(gae.lmbda), float(gae.beta)) == pytest.approx(
        (0.91, 0.97, 0.83, beta)
    )


@pytest.mark.parametrize(
    "novelty, cls, alpha",
    [
        ("bigan", BiGANNovelty, 0.9),
        ("bigan_lg", BiGANNovelty, 1.0),
        ("bigan_ld", BiGANNovelty, 0.0),
        ("rnd", RNDNovelty, None),
        ("vae", VAENovelty, None),
        ("gaex", GAEXNovelty, None),
    ],
)
def test_novelty_builds_that_estimator_and_trains_it(novelty, cls, alpha, tmp_path, monkeypatch):
    recipe = trainer_module
    caught: dict[str, list] = {}
    _catch(monkeypatch, recipe, "NoveltyTrainer", caught)
    _main(recipe, tmp_path, "env=multiroom", f"novelty={novelty}", "total_frames=64")
    (trainer,) = caught["NoveltyTrainer"]
    assert type(trainer.estimator) is cls
    if alpha is not None:
        assert trainer.estimator.alpha == alpha
    assert all(opt.state for opt in trainer.optimizers.values())  # each of its optimisers stepped on the batch
    assert trainer.joint_step is False  # the default: alternating steps


def test_novelty_joint_step_reaches_the_estimators_trainer(tmp_path, monkeypatch):
    caught: dict[str, list] = {}
    _catch(monkeypatch, trainer_module, "NoveltyTrainer", caught)
    _main(trainer_module, tmp_path, "env=multiroom", "novelty=bigan", "novelty_joint_step=true", "total_frames=64")
    (trainer,) = caught["NoveltyTrainer"]
    assert trainer.joint_step is True and all(opt.state for opt in trainer.optimizers.values())


def _emulated_bfloat16_warning():
    """A bfloat16 run on this machine: the recipe's warning where the CPU emulates bfloat16, none elsewhere."""
    if cpu_computes_bfloat16() is False:
        return pytest.warns(UserWarning, match="torch emulates it")
    return contextlib.nullcontext()


@pytest.mark.parametrize("native", [True, False, None])
def test_a_bfloat16_run_warns_only_on_a_cpu_that_emulates_bfloat16(native, tmp_path, monkeypatch):
    monkeypatch.setattr(trainer_module, "cpu_computes_bfloat16", lambda: native)
    cfg = parse_overrides(
        [*TINY, SMALL_NETS, "env=multiroom", "novelty=bigan", "compute_dtype=bfloat16", f"output_dir={tmp_path}"]
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        AdventurerTrainer(cfg).shutdown()
    emulated = [w for w in caught if "torch emulates it" in str(w.message)]
    assert len(emulated) == (native is False)  # None: no /proc/cpuinfo to read, nothing said


def test_cpu_bfloat16_flags_are_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 avx512f\n\nprocessor\t: 1\nflags\t\t: fpu avx2\n")
    assert cpu_computes_bfloat16(info) is False  # AVX-512 without its BF16 extension
    info.write_text("flags\t\t: fpu avx2 avx512f avx512_bf16\n")
    assert cpu_computes_bfloat16(info) is True
    info.write_text("flags\t\t: fpu amx_tile amx_bf16\n")
    assert cpu_computes_bfloat16(info) is True
    assert cpu_computes_bfloat16(tmp_path / "missing") is None


def test_compute_dtype_reaches_the_trunk_and_the_estimators_trainer(tmp_path, monkeypatch):
    caught: dict[str, list] = {}
    _catch(monkeypatch, trainer_module, "NoveltyTrainer", caught)
    make_models, built = trainer_module.make_models, []

    def spy(*args, **kwargs):
        built.append(make_models(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(trainer_module, "make_models", spy)
    with _emulated_bfloat16_warning():
        _main(trainer_module, tmp_path, "env=multiroom", "novelty=bigan", "compute_dtype=bfloat16", "total_frames=64")
    (trainer,) = caught["NoveltyTrainer"]
    assert trainer.compute_dtype is torch.bfloat16 and all(opt.state for opt in trainer.optimizers.values())
    ((actor, _, _),) = built
    (trunk,) = [m for m in actor.modules() if isinstance(m, ImageTrunk)]
    assert trunk.compute_dtype is torch.bfloat16


def bfloat16_run_keeps_float32_results(tmp_path, device: str) -> None:
    """compute_dtype=bfloat16: the collected log-probabilities and logits, the
    critic's values and the estimator's scores are float32, one update gives
    finite logs, and the weights stay float32."""
    cfg = parse_overrides(
        [*TINY, SMALL_NETS, "env=multiroom", "novelty=bigan", f"device={device}", "compute_dtype=bfloat16"]
        + ["eval_every=0", "total_frames=128", f"output_dir={tmp_path}"]
    )
    with _emulated_bfloat16_warning() if device == "cpu" else contextlib.nullcontext():
        trainer = AdventurerTrainer(cfg)
    try:
        batch = next(iter(trainer.collector))
        assert batch["action_log_prob"].dtype == batch["logits"].dtype == torch.float32
        logs = trainer.learn(batch)
        assert all(torch.isfinite(torch.tensor(v)) for v in logs.values()), logs
        with torch.no_grad():
            assert trainer.critic(batch.clone())["state_value"].dtype == torch.float32
            assert trainer.novelty.estimator.score(batch["pixels"][:4]).dtype == torch.float32
        assert all(p.dtype == torch.float32 for p in trainer.actor.parameters())
        assert all(p.dtype == torch.float32 for p in trainer.novelty.estimator.parameters())
    finally:
        trainer.shutdown()


def test_bfloat16_run_keeps_float32_results(tmp_path):
    bfloat16_run_keeps_float32_results(tmp_path, "cpu")


def test_ppo_moves_the_actor_and_critic(tmp_path, monkeypatch):
    recipe = trainer_module
    built = {}
    make_models = recipe.make_models

    def keep(*a, **k):
        models = make_models(*a, **k)
        built["before"] = {
            n: {k: v.clone() for k, v in m.state_dict().items()} for n, m in zip(("actor", "critic"), models[:2])
        }
        built["models"] = models
        return models

    monkeypatch.setattr(recipe, "make_models", keep)
    _main(recipe, tmp_path, "env=multiroom", "novelty=none", "total_frames=64")
    for name, module in zip(("actor", "critic"), built["models"][:2]):
        moved = [k for k, v in module.state_dict().items() if not torch.equal(v, built["before"][name][k])]
        assert moved, f"the PPO update left every {name} weight where it was"


def test_the_recipe_syncs_worker_weights_once_per_iteration_and_workers_act_on_them(tmp_path, monkeypatch):
    """With collector=multi, each batch after the first was collected with the
    policy the previous PPO update left: its action log-probs are the
    learner's actor's, which they would not be without the sync."""
    recipe = trainer_module
    syncs, checked, actors = [], [], []
    make_collector, ppo_update = recipe.make_collector, recipe.ppo_update

    def counting(env_fn, actor, **k):
        actors.append(actor)
        collector = make_collector(env_fn, actor, **k)
        sync = collector.update_policy_weights_

        def counted(*args, **kwargs):
            syncs.append(len(checked))
            return sync(*args, **kwargs)

        collector.update_policy_weights_ = counted
        return collector

    def check_log_probs(loss_fn, optim, batch, **kwargs):
        (actor,) = actors
        with torch.no_grad():
            log_prob = actor.get_dist(batch.exclude("action_log_prob").clone()).log_prob(batch["action"])
        checked.append(bool(torch.allclose(batch["action_log_prob"], log_prob, rtol=1e-4, atol=1e-4)))
        return ppo_update(loss_fn, optim, batch, **kwargs)

    monkeypatch.setattr(recipe, "make_collector", counting)
    monkeypatch.setattr(recipe, "ppo_update", check_log_probs)
    _main(recipe, tmp_path, "env=multiroom", "novelty=rnd", "collector=multi", "num_workers=2", "total_frames=192")
    assert syncs == [1, 2, 3]  # once per iteration, after its PPO update
    assert checked == [True, True, True]


def test_async_collection_runs_at_most_one_update_behind(tmp_path, monkeypatch):
    """collector=async: one worker collects (and scores) the next batch while the learner updates on this
    one. Each batch starts with the policy of one update before, and every step of it was taken with that
    policy or the one the learner has now (the worker applies weights as they arrive): a lag of at most one
    update, which PPO's ratio against the stored log-probs accounts for."""
    import copy

    recipe = trainer_module
    seen, actors = [], []
    make_collector, ppo_update = recipe.make_collector, recipe.ppo_update

    def keeping(env_fn, actor, **k):
        assert k["asynchronous"] and k["num_workers"] == 1 and k["novelty"] is not None  # scored in the worker
        actors.append(actor)
        return make_collector(env_fn, actor, **k)

    def check(loss_fn, optim, batch, **kwargs):
        (actor,) = actors
        td = batch.exclude("action_log_prob").clone()
        with torch.no_grad():
            now = torch.isclose(actor.get_dist(td).log_prob(batch["action"]), batch["action_log_prob"], atol=1e-4)
            before = (
                torch.isclose(seen[-1][1].get_dist(td).log_prob(batch["action"]), batch["action_log_prob"], atol=1e-4)
                if seen
                else now
            )
        seen.append(((now.reshape(-1), before.reshape(-1)), copy.deepcopy(actor)))
        return ppo_update(loss_fn, optim, batch, **kwargs)

    monkeypatch.setattr(recipe, "make_collector", keeping)
    monkeypatch.setattr(recipe, "ppo_update", check)
    out = _main(recipe, tmp_path, "env=multiroom", "novelty=rnd", "collector=async", "total_frames=256")
    assert (out / "checkpoint.pt").is_file() and len(seen) == 4
    (now, _), _ = seen[0]
    assert now.all()  # the first batch: the initial policy, which the learner still has
    for (now, before), _ in seen[1:]:
        assert before[0] and (now | before).all()  # starts one update behind, never further
    assert any(not now.all() for (now, _), _ in seen[1:])  # and the lag is real: not every step is the learner's


class _Inline:
    """An executor that runs what it is given at once, in the calling thread (the update before PPO's, in turn)."""

    def submit(self, fn, *args):
        from concurrent.futures import Future

        done = Future()
        done.set_result(fn(*args))
        return done

    def shutdown(self, wait=True):
        pass


def test_the_estimators_update_beside_ppo_computes_what_it_computes_in_turn(tmp_path):
    """novelty_concurrent=true: the estimator's update in a thread beside the PPO update logs, and leaves the
    estimator and the policy, exactly as the same update run in turn, and draws nothing from torch's global
    generator (which PPO's minibatches draw from meanwhile)."""

    def run(name, executor=None):
        cfg = parse_overrides(
            [*TINY, SMALL_NETS, "env=multiroom", "novelty=bigan", "novelty_concurrent=true", "total_frames=192"]
            + ["eval_every=0", "seed=3", f"output_dir={tmp_path / name}"]
        )
        trainer = AdventurerTrainer(cfg)
        if executor is not None:
            trainer._beside_ppo.shutdown()
            trainer._beside_ppo = executor
        try:
            trainer.train()
        finally:
            trainer.shutdown()
        return trainer

    threaded, in_turn = run("threaded"), run("in_turn", _Inline())
    for a, b in ((threaded.novelty.estimator, in_turn.novelty.estimator), (threaded.actor, in_turn.actor)):
        assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    logged = {}
    for name in ("threaded", "in_turn"):
        root = tmp_path / name / "csv" / "scalars"
        logged[name] = {
            str(f.relative_to(root)): f.read_text() for f in sorted(root.rglob("*.csv")) if f.parent.name != "time"
        }
    assert logged["threaded"] == logged["in_turn"] and "novelty/loss_discriminator.csv" in logged["threaded"]
    trainer = AdventurerTrainer(  # a fresh batch: the estimator's update alone leaves the global generator as it was
        parse_overrides(
            [*TINY, SMALL_NETS, "env=multiroom", "novelty=bigan", "novelty_concurrent=true"]
            + ["eval_every=0", f"output_dir={tmp_path / 'draws'}"]
        )
    )
    try:
        batch = trainer.novelty(next(iter(trainer.collector)))
        before = torch.get_rng_state()
        logs, seconds = trainer._estimator_update(batch)
        assert torch.equal(torch.get_rng_state(), before) and logs["steps"] > 0 and seconds > 0
    finally:
        trainer.shutdown()
    with pytest.raises(ValueError, match="novelty_concurrent=true runs the estimator's update beside PPO's"):
        parse_overrides(["novelty=none", "novelty_concurrent=true"])
