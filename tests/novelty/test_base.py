import functools

import pytest
import torch

from torchrl_adventurer.novelty import (
    BiGANNovelty,
    NoveltyEstimator,
    NoveltyTrainer,
    RunningObsNorm,
    estimator_names,
    make_estimator,
)


def test_running_obs_norm_matches_full_batch_statistics():
    norm = RunningObsNorm((3, 4))
    chunks = [torch.randn(n, 3, 4) * 2 + 1 for n in (5, 17, 1, 40)]
    for c in chunks:
        norm.update(c)
    full = torch.cat(chunks)
    torch.testing.assert_close(norm.mean, full.mean(0))
    torch.testing.assert_close(norm.var, full.var(0, unbiased=False), rtol=1e-4, atol=1e-5)
    assert int(norm.count) == full.shape[0]
    x = torch.full((1, 3, 4), 1e6)
    assert norm(x).max() == norm.clip  # clipped


@pytest.mark.parametrize("shape", [(8,), (1, 84, 84)])
def test_score_shape_and_uint8_scaling(shape):
    est = make_estimator("bigan", shape)
    if len(shape) == 3:
        raw = torch.randint(0, 256, (2, 3, *shape), dtype=torch.uint8)
        torch.testing.assert_close(est.score(raw), est.score(raw.float() / 255), rtol=1e-4, atol=1e-4)
    else:
        raw = torch.randn(2, 3, *shape)
    s = est.score(raw)
    assert s.shape == (2, 3) and torch.isfinite(s).all() and not s.requires_grad


@pytest.mark.parametrize(
    "obs, err, match",
    [
        (torch.randn(4, 7), ValueError, "shape"),
        (torch.randint(0, 5, (4, 8), dtype=torch.int32), TypeError, "dtype"),
        (torch.full((4, 8), float("nan")), ValueError, "non-finite"),
        (torch.full((4, 8), float("inf")), ValueError, "non-finite"),
    ],
)
def test_bad_input_raises_clear_error(obs, err, match):
    est = make_estimator("bigan", (8,))
    with pytest.raises(err, match=match):
        est.score(obs)
    with pytest.raises(err, match=match):
        NoveltyTrainer(est).step(obs)


def test_registry_errors_and_config_validation():
    assert "bigan" in estimator_names()
    with pytest.raises(ValueError, match="unknown novelty estimator 'bigann'.*bigan"):
        make_estimator("bigann", (8,))
    with pytest.raises(ValueError, match="alpha"):
        BiGANNovelty((8,), alpha=1.5)
    with pytest.raises(ValueError, match="observation_shape"):
        BiGANNovelty((4, 4))
    with pytest.raises(ValueError, match="recon_loss must be one of .*'l2'.*got 'mse'"):
        BiGANNovelty((8,), recon_loss="mse")
    with pytest.raises(ValueError, match="learning rates"):
        NoveltyTrainer(BiGANNovelty((8,)), lr=-1.0)


def test_ablations_weigh_the_components():
    torch.manual_seed(0)
    x = torch.randn(16, 8)
    full = make_estimator("bigan", (8,))
    l_g, l_d = full.components(x)
    torch.testing.assert_close(full.score(x), 0.9 * l_g + 0.1 * l_d)
    lg_only = make_estimator("bigan_lg", (8,))
    lg_only.load_state_dict(full.state_dict())
    torch.testing.assert_close(lg_only.score(x), l_g)
    ld_only = make_estimator("bigan_ld", (8,))
    ld_only.load_state_dict(full.state_dict())
    torch.testing.assert_close(ld_only.score(x), l_d)


def test_state_dict_round_trip_keeps_scores_and_normaliser():
    est = make_estimator("bigan", (8,))
    trainer = NoveltyTrainer(est)
    data = torch.randn(256, 8) * 3
    trainer.fit(data, steps=5, batch_size=32)
    clone = make_estimator("bigan", (8,))
    clone.load_state_dict(est.state_dict())
    torch.testing.assert_close(clone.score(data[:10]), est.score(data[:10]))
    assert int(clone.obs_norm.count) == 160


def test_trainer_fits_vector_data_and_separates_an_outlier_set():
    from torchrl_adventurer.validation import auroc

    torch.manual_seed(0)
    basis = torch.randn(2, 16)
    familiar = torch.randn(2000, 2) @ basis  # a 2-d plane in 16-d
    novel = torch.randn(500, 16)
    est = make_estimator("bigan", (16,))
    hist = NoveltyTrainer(est).fit(familiar[:1500], steps=300, batch_size=64)
    assert hist[-1]["loss_reconstruction"] < hist[0]["loss_reconstruction"]
    assert auroc(est.score(familiar[1500:]), est.score(novel)) > 0.9


def test_trainer_steps_groups_in_order_and_only_their_params():
    """One step: the discriminator's Adam step moves the discriminator alone (encoder and
    generator as before it), then the generator's moves the encoder and generator alone
    (the discriminator as the first step left it)."""
    torch.manual_seed(0)
    est = make_estimator("bigan", (8,))
    trainer = NoveltyTrainer(est)
    assert list(trainer.groups) == ["discriminator", "generator"]
    trained = {k: p for k, p in est.named_parameters() if p.requires_grad}  # not the EMA copies
    side = {
        "discriminator": {k for k in trained if k.startswith(("d_x.", "d_z.", "d_joint.", "d_out."))},
        "generator": {k for k in trained if k.startswith(("encoder.", "generator."))},
    }
    assert side["discriminator"] | side["generator"] == set(trained)
    for group, names in side.items():
        assert {id(p) for p in trainer.groups[group][0]} == {id(trained[k]) for k in names}, group

    def weights():
        return {k: p.detach().clone() for k, p in trained.items()}

    at_step = {}  # the weights as each group's optimiser is about to step

    def record(group, step, *args, **kwargs):
        at_step[group] = weights()
        return step(*args, **kwargs)

    for group, opt in trainer.optimizers.items():
        opt.step = functools.partial(record, group, opt.step)
    before = weights()
    trainer.step(torch.randn(32, 8))
    after = weights()
    assert list(at_step) == ["discriminator", "generator"]
    assert all(torch.equal(at_step["discriminator"][k], before[k]) for k in before)  # nothing moved before it
    moved_by_d = {k for k in before if not torch.equal(before[k], at_step["generator"][k])}
    moved_by_g = {k for k in before if not torch.equal(at_step["generator"][k], after[k])}
    assert moved_by_d and moved_by_d <= side["discriminator"], moved_by_d - side["discriminator"]
    assert moved_by_g and moved_by_g <= side["generator"], moved_by_g - side["generator"]
    assert {k.split(".")[0] for k in moved_by_g} == {"encoder", "generator"}  # both trained on their side
    assert {k.split(".")[0] for k in moved_by_d} == {"d_x", "d_z", "d_joint", "d_out"}
    assert isinstance(est, NoveltyEstimator)


@pytest.mark.parametrize("shape", [(1, 84, 84), (3, 32, 32), (4, 36, 36), (2, 50, 40), (1, 18, 18)])
def test_decoder_mirrors_the_trunk_at_any_size(shape):
    from torchrl_adventurer.novelty.networks import ConvDecoder, conv_trunk, lrelu

    x = torch.randn(3, *shape)
    z = torch.nn.Sequential(conv_trunk(shape[0], (8, 8, 8), hw=shape[1:], act=lrelu), torch.nn.LazyLinear(5))(x)
    dec = ConvDecoder(5, shape, (8, 8, 8))
    out = dec(z)
    assert out.shape == x.shape
    # every output pixel depends on the latent (the crop keeps no dead border)
    with torch.no_grad():
        assert ((dec(z) - dec(z + 1.0)).abs() > 0).all()


def test_images_below_the_trunks_minimum_raise():
    with pytest.raises(ValueError, match="too small"):
        make_estimator("bigan", (1, 6, 6))


def test_misleading_image_inputs_get_errors_that_name_the_fix():
    # HWC frames (gymnasium's layout) instead of CHW: name ToTensorImage, not "too small for the conv trunk"
    with pytest.raises(ValueError, match="channels-last.*ToTensorImage"):
        make_estimator("rnd", (210, 160, 3))
    est = make_estimator("rnd", (3, 28, 28))
    with pytest.raises(ValueError, match="channels-last.*ToTensorImage"):
        est.score(torch.randint(0, 256, (2, 28, 28, 3), dtype=torch.uint8))
    # a frame stack given to a one-frame estimator (the trainer included)
    stack = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"stack of 4 frames .* obs\[\.\.\., -1:, :, :\]"):
        NoveltyTrainer(make_estimator("rnd", (1, 84, 84))).step(stack)
    # float frames in 0-255 would score differently from the same uint8 frames
    frames = torch.randint(0, 256, (2, 3, 28, 28), dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\].*divide by 255"):
        est.score(frames.float())
    torch.testing.assert_close(est.score(frames), est.score(frames.float() / 255))


@pytest.mark.parametrize("name", ["bigan", "rnd", "vae", "gaex"])
def test_estimators_pickle_through_their_recipe_spectral_norm_included(name):
    import pickle

    from torchrl_adventurer.novelty import make_estimator

    est = make_estimator(name, (1, 28, 28), latent_dim=8)
    x = torch.rand(6, 1, 28, 28)
    est.update_normalizer(x)
    copy = pickle.loads(pickle.dumps(est))  # torch alone refuses parametrized modules (BiGAN's spectral norm)
    torch.testing.assert_close(copy.score(x), est.score(x))
    assert copy.stale_copy_reason() is None  # unpickled in the process that built it


@pytest.mark.parametrize("name", ["bigan", "rnd"])
def test_a_diverging_update_is_rolled_back_and_skipped(name):
    """A huge learning rate makes the second step's losses NaN: update() undoes
    the whole update (weights, normaliser and Adam state as before it), counts
    it, and gives up only after max_consecutive_failures in a row."""
    from torchrl_adventurer.novelty import NonFiniteUpdate

    est = make_estimator(name, (1, 28, 28), latent_dim=8, hidden=32, channels=(8, 8, 8))
    trainer = NoveltyTrainer(est, lr=1e10, max_consecutive_failures=3)
    data = torch.randint(0, 255, (256, 1, 28, 28), dtype=torch.uint8)
    scores = est.score(data)
    est.update_normalizer(data)  # update() folds the batch in first: its statistics are kept, not rolled back
    trainer.update_normalizer = False
    weights = {k: v.clone() for k, v in est.state_dict().items()}
    sane = dict(weights)
    optim = [opt.state_dict()["state"] for opt in trainer.optimizers.values()]
    for attempt in (1, 2):
        logs = trainer.update(data)
        assert logs["skipped_updates"] == 1.0 and logs["steps"] == 0.0 and logs["familiarity_drop"] == 0.0
        assert trainer.skipped_updates == attempt == trainer.consecutive_failures
        for k, v in est.state_dict().items():
            torch.testing.assert_close(v, weights[k])  # every weight and buffer as before the update
        assert [opt.state_dict()["state"] for opt in trainer.optimizers.values()] == optim == [{}] * len(optim)
    assert torch.isfinite(est.score(data)).all() and not torch.equal(est.score(data), scores)  # the normaliser moved
    with pytest.raises(
        NonFiniteUpdate, match="3 estimator updates in a row were rolled back .*max_consecutive_failures=3"
    ):
        trainer.update(data)
    trainer.step(data[:64])  # the first step at this rate is still finite ...
    weights = {k: v.clone() for k, v in est.state_dict().items()}
    with pytest.raises(NonFiniteUpdate, match="non-finite estimator loss or gradient in group"):
        trainer.step(data[:64])  # ... the second is not, and a direct step undoes itself
    for k, v in est.state_dict().items():
        torch.testing.assert_close(v, weights[k])
    est.load_state_dict(sane)
    good = NoveltyTrainer(est, max_consecutive_failures=3)
    good.consecutive_failures = 2
    assert (
        good.update(data)["skipped_updates"] == 0.0 and good.consecutive_failures == 0
    )  # a finite update resets the count


def test_nonfinite_novelty_is_replaced_before_the_normaliser():
    from tensordict import TensorDict

    from torchrl_adventurer.envs import IntrinsicRewardNorm, replace_nonfinite_novelty

    batch = TensorDict(
        {
            "next": {
                "novelty": torch.tensor([[1.0], [float("nan")], [3.0], [float("inf")]]),
                "reward": torch.zeros(4, 1),
            }
        },
        [4],
    )
    with pytest.raises(ValueError, match="non-finite novelty"):
        IntrinsicRewardNorm()(batch.clone())
    assert replace_nonfinite_novelty(batch) == 2
    assert batch["next", "novelty"].flatten().tolist() == [1.0, 2.0, 3.0, 2.0]
    assert torch.isfinite(IntrinsicRewardNorm()(batch)["next", "intrinsic_reward"]).all()
    assert replace_nonfinite_novelty(batch) == 0


@pytest.mark.parametrize(
    "name, shape", [("bigan", (8,)), ("gaex", (8,)), ("vae", (8,)), ("bigan+rnd", (8,)), ("bigan", (1, 36, 36))]
)
def test_a_trainer_with_its_own_generator_draws_nothing_from_the_global_one(name, shape):
    """NoveltyTrainer(generator=g): the update's subsets and minibatches and the losses' noise (BiGAN's and GAEX's
    z, GAEX's reference noise, the VAE's reparameterisation) come from g, so an update that runs beside other work
    (novelty_concurrent) repeats: two trainers from one initialisation and one generator seed end equal, and the
    global generator is where it was. Its state is in the trainer's state_dict."""
    data = torch.rand(96, *shape)

    def fitted():
        torch.manual_seed(3)
        est = make_estimator(name, shape)
        trainer = NoveltyTrainer(est, generator=torch.Generator().manual_seed(11))
        before = torch.get_rng_state()
        logs = trainer.update(data, epochs=2, minibatches=2)
        assert torch.equal(torch.get_rng_state(), before), "the update drew from torch's global generator"
        return est, trainer, logs

    (a, trainer, logs_a), (b, _, logs_b) = fitted(), fitted()
    assert logs_a == logs_b and logs_a["steps"] == 4.0
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    state = trainer.state_dict()
    drawn = torch.rand(3, generator=trainer.generator)
    trainer.load_state_dict(state)  # a resume draws what the run would have drawn next
    assert torch.equal(torch.rand(3, generator=trainer.generator), drawn)


def test_drawing_from_nests_and_leaves_nothing_on_the_estimator():
    est = make_estimator("bigan+rnd", (8,))
    outer, inner = torch.Generator().manual_seed(1), torch.Generator().manual_seed(2)
    with est.drawing_from(outer):
        with est.drawing_from(inner):
            assert all(m._rng is inner for m in est.modules() if isinstance(m, NoveltyEstimator))
        assert all(m._rng is outer for m in est.modules() if isinstance(m, NoveltyEstimator))
    assert all(m._rng is None and "_rng" not in m.__dict__ for m in est.modules() if isinstance(m, NoveltyEstimator))
