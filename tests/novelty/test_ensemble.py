"""EnsembleNovelty (``novelty=bigan+rnd``): members trained on the same states, standardised scores combined."""

import pickle

import pytest
import torch

from torchrl_adventurer.config import parse_overrides
from torchrl_adventurer.novelty import EnsembleNovelty, NoveltyTrainer, is_estimator_name, make_estimator

KW = {"members_kwargs": {"bigan": {"hidden": 16, "latent_dim": 4}, "rnd": {"hidden": 16, "latent_dim": 8}}}


def _ensemble(**kw):
    return make_estimator("bigan+rnd", (6,), **KW, **kw)


@pytest.mark.parametrize("standardize", ["zscore", "scale"])
@pytest.mark.parametrize("combine", ["mean", "max"])
def test_the_score_is_the_combination_of_the_members_standardised_scores(combine, standardize):
    est = _ensemble(combine=combine, standardize=standardize)
    data, probe = torch.randn(256, 6), torch.randn(9, 6) * 2
    est.update_normalizer(data)  # the members' input normalisers, then the score statistics
    bigan, rnd = est.members["bigan"], est.members["rnd"]
    z = []
    for m in (bigan, rnd):
        seen = m.score(data)  # the member on its own: its own preprocessing and input normaliser
        centre = seen.mean() if standardize == "zscore" else 0.0
        z.append((m.score(probe) - centre) / seen.std(unbiased=False))
    want = torch.stack(z, -1).mean(-1) if combine == "mean" else torch.stack(z, -1).amax(-1)
    torch.testing.assert_close(est.score(probe), want, rtol=1e-4, atol=1e-4)


def test_scale_standardisation_keeps_scores_non_negative_where_z_scores_are_not():
    zscore, scale = _ensemble(), _ensemble(standardize="scale")
    scale.load_state_dict(zscore.state_dict())  # the same members, the same statistics
    data = torch.randn(256, 6)
    for est in (zscore, scale):
        est.update_normalizer(data)
    z, s = zscore.score(data), scale.score(data)
    assert bool((z < 0).any()) and bool((s >= 0).all())  # below the members' means a z-score is negative
    # with the mean, both rank states alike: they differ by the constant mean_m(mu_m / sigma_m)
    torch.testing.assert_close(s - z, torch.full_like(z, float((s - z).mean())), rtol=1e-4, atol=1e-4)
    assert "standardize='scale'" in repr(scale)


def test_before_any_statistics_the_raw_scores_combine():
    est = _ensemble()
    for m in est.members.values():
        m.obs_norm = None  # nothing to normalise either: the members score raw inputs
    x = torch.randn(5, 6)
    torch.testing.assert_close(est.score(x), (est.members["bigan"].score(x) + est.members["rnd"].score(x)) / 2)


def test_the_trainer_steps_every_member_on_the_same_minibatch():
    est = _ensemble()
    before = {n: [p.detach().clone() for p in m.parameters() if p.requires_grad] for n, m in est.members.items()}
    logs = NoveltyTrainer(est).step(torch.randn(32, 6))
    assert {k for k in logs if k.startswith("loss_")} == {
        "loss_bigan_discriminator",
        "loss_bigan_generator",
        "loss_bigan_reconstruction",
        "loss_rnd_prediction",
    }
    assert set(est.param_groups()) == {"bigan.discriminator", "bigan.generator", "rnd.predictor"}
    for name, m in est.members.items():
        after = [p for p in m.parameters() if p.requires_grad]
        assert any(not torch.equal(a, b) for a, b in zip(before[name], after)), name
    assert int(est.members["bigan"].ema_steps) == 1  # the members' own per-step hooks ran


def test_it_pickles_and_loads_its_state_like_any_estimator():
    est = _ensemble()
    est.update_normalizer(torch.randn(64, 6))
    x = torch.randn(4, 6)
    copy = pickle.loads(pickle.dumps(est))  # what a spawned worker gets
    torch.testing.assert_close(copy.score(x), est.score(x))
    fresh = _ensemble()
    fresh.load_state_dict(est.state_dict())
    torch.testing.assert_close(fresh.score(x), est.score(x))
    assert est.embed(x).shape == (4, 4 + 8)  # the members' embeddings side by side


def test_names_and_settings_are_checked():
    assert is_estimator_name("bigan+rnd") and is_estimator_name("rnd") and not is_estimator_name("bigan+bigan")
    with pytest.raises(ValueError, match="unknown novelty estimator 'bigan\\+foo'.*joined by '\\+'"):
        make_estimator("bigan+foo", (6,))
    with pytest.raises(ValueError, match="members_kwargs names \\['vae'\\]"):
        make_estimator("bigan+rnd", (6,), members_kwargs={"vae": {}})
    with pytest.raises(ValueError, match="unknown ensemble keywords \\['hidden'\\].*members_kwargs"):
        make_estimator("bigan+rnd", (6,), hidden=8)
    with pytest.raises(TypeError, match="non-ensemble"):
        EnsembleNovelty({"a": _ensemble(), "b": make_estimator("rnd", (6,))})
    assert make_estimator("bigan+rnd", (6,), alpha=0.5).members["bigan"].alpha == 0.5  # alpha reaches the BiGAN
    assert parse_overrides(["novelty=bigan+rnd", "episodic=sum"]).estimator_kwargs() == {"alpha": 0.9}
    with pytest.raises(ValueError, match="episodic=product needs non-negative.*set episodic=sum.*standardize"):
        parse_overrides(["novelty=bigan+rnd", "episodic=product"])
    cfg = parse_overrides(["novelty=bigan+rnd", 'novelty_kwargs={"standardize":"scale"}', "episodic=product"])
    assert make_estimator(cfg.novelty, (6,), **KW, **cfg.estimator_kwargs()).standardize == "scale"
    with pytest.raises(ValueError, match="standardize must be 'zscore' or 'scale', got 'minmax'"):
        make_estimator("bigan+rnd", (6,), standardize="minmax")


@pytest.mark.parametrize("name", ["rnd", "bigan", "bigan+rnd"])
def test_the_training_losses_in_torchrl_loss_contract(name):
    from tensordict import TensorDict

    from torchrl_adventurer.novelty import NoveltyLoss

    kwargs = KW if "+" in name else {"hidden": 16, "latent_dim": 4}
    est = make_estimator(name, (6,), **kwargs)
    loss = NoveltyLoss(est)
    loss.set_keys(observation=("next", "observation"))
    batch = TensorDict({"next": {"observation": torch.randn(16, 6)}}, [16])
    torch.manual_seed(1)
    out = loss(batch)
    assert sorted(out.keys()) == sorted(loss.out_keys) == sorted(est.loss_keys)
    torch.manual_seed(1)
    direct = est.loss(batch["next", "observation"])  # the same terms as the estimator's own
    for k in out.keys():  # (the BiGAN's spectral norm steps its power iteration at every training-mode call)
        torch.testing.assert_close(out[k], direct[k], rtol=1e-3, atol=1e-4)
    torch.manual_seed(1)
    summed_loss = NoveltyLoss(est, reduction="sum")
    summed_loss.set_keys(observation=("next", "observation"))
    summed = summed_loss(batch)
    torch.testing.assert_close(summed[loss.out_keys[0]], out[loss.out_keys[0]] * 16, rtol=1e-3, atol=1e-4)
    assert set(loss.param_groups()) == set(est.param_groups())
    with pytest.raises(ValueError, match="reduction must be 'mean' or 'sum'"):
        NoveltyLoss(est, reduction="none")
    with pytest.raises(KeyError, match="no 'observation'.*set_keys"):
        NoveltyLoss(est)(batch)
