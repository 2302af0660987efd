"""The estimators' novelty scores and losses, and Eq. 5's sigma floor, pinned
against hand computations.

Each test builds a tiny estimator, fits its input normaliser to shifted and
scaled data (some test inputs fall outside the +-5 clip), and recomputes the
documented formula from the estimator's sub-networks with plain torch ops:
the normaliser, the reductions, the weights and the signs are written out
here, so dropping a term, changing a reduction or a weight, skipping the
normaliser or flipping a sign fails a test. Spectral-norm layers are called in
eval mode (no power iteration), as ``score`` does; the losses are pinned in
eval mode too, so both sides see the same spectral-normalised weights.
"""

import copy
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_adventurer.envs import IntrinsicRewardNorm
from torchrl_adventurer.novelty import GAEXNovelty, NoveltyTrainer, RNDNovelty, VAENovelty, make_estimator

SHAPES = [(6,), (1, 20, 20)]
CHANNELS = (4, 8, 8)
CLIP, EPS = 5.0, 1e-4  # RunningObsNorm's documented defaults


def _data(shape):
    """Training states and 5 test states, some of whose elements the normaliser clips."""
    if len(shape) == 1:
        train = torch.randn(64, *shape) * 3 + 2
        test = torch.randn(5, *shape) * 3 + 2
        test[0] *= 20  # far outside: clipped at +-5
    else:
        train = 0.45 + 0.1 * torch.rand(64, *shape)  # per-pixel std ~0.03
        test = torch.rand(5, *shape)  # many pixels more than 5 std away
    return train, test


def _normalised(x, train):
    """RunningObsNorm by hand: per-element (x - mean) / sqrt(var + eps), clipped."""
    mean, var = train.mean(0), train.var(0, unbiased=False)
    return ((x - mean) / torch.sqrt(var + EPS)).clamp(-CLIP, CLIP)


def _per_sample_mean(t):
    return t.reshape(t.shape[0], -1).mean(1)


def _bce_real(logit):
    """-log D, D = sigmoid(logit): the cross-entropy of calling a pair real."""
    return -torch.log(torch.sigmoid(logit))


def _bce_fake(logit):
    """-log(1 - D): the cross-entropy of calling a pair fake."""
    return -torch.log(1 - torch.sigmoid(logit))


@pytest.mark.parametrize("shape", SHAPES)
def test_rnd_score_is_mean_squared_error_on_normalised_input(shape):
    """RND (Burda et al. 2018): B(s) = mean_k (f_pred(s)_k - f_target(s)_k)^2 with
    s normalised per element; loss_prediction is its batch mean."""
    est = RNDNovelty(shape, latent_dim=8, hidden=16, channels=CHANNELS)
    train, x = _data(shape)
    est.update_normalizer(train)
    est.eval()
    xn = _normalised(x, train)
    with torch.no_grad():
        expected = ((est.predictor(xn) - est.target(xn)) ** 2).sum(-1) / 8
        loss = est.loss(x)["loss_prediction"]
    torch.testing.assert_close(est.score(x), expected)
    torch.testing.assert_close(loss, expected.mean())


@pytest.mark.parametrize("shape", SHAPES)
def test_vae_score_is_squared_error_of_the_posterior_mean_decoding(shape):
    """VAE: B(s) = mean_i (s_i - Dec(mu(s))_i)^2 on the normalised s, mu the first
    half of the encoder's output (the second half is log sigma^2)."""
    est = VAENovelty(shape, latent_dim=3, hidden=16, channels=CHANNELS)
    train, x = _data(shape)
    est.update_normalizer(train)
    est.eval()
    xn = _normalised(x, train)
    with torch.no_grad():
        mu = est.encoder(xn)[:, :3]
        expected = _per_sample_mean((xn - est.decoder(mu)) ** 2)
    torch.testing.assert_close(est.score(x), expected)


@pytest.mark.parametrize("shape", SHAPES)
def test_vae_loss_is_the_negative_elbo_per_element(shape):
    """VAE loss: 0.5 * mean (s - Dec(z))^2 with z = mu + sigma * eps, and
    kl_weight * KL(N(mu, sigma^2) || N(0, I)) / n_elements (Kingma & Welling's
    closed form), on the normalised s."""
    est = VAENovelty(shape, latent_dim=3, hidden=16, channels=CHANNELS, kl_weight=0.5)
    train, x = _data(shape)
    est.update_normalizer(train)
    est.eval()
    xn = _normalised(x, train)
    torch.manual_seed(7)
    losses = est.loss(x)
    torch.manual_seed(7)
    eps = torch.randn(x.shape[0], 3)  # the one random draw of VAENovelty._loss
    with torch.no_grad():
        mu, logvar = est.encoder(xn)[:, :3], est.encoder(xn)[:, 3:]
        z = mu + torch.exp(logvar / 2) * eps
        rec = 0.5 * ((xn - est.decoder(z)) ** 2).mean()
        kl = (-0.5 * (1 + logvar - mu**2 - logvar.exp()).sum(1)).mean()
    torch.testing.assert_close(losses["loss_reconstruction"], rec)
    torch.testing.assert_close(losses["loss_kl"], 0.5 * kl / math.prod(shape))


@pytest.mark.parametrize("shape", SHAPES)
def test_gaex_score_is_minus_log_d_on_the_raw_input(shape):
    """GAEX (Hong et al. 2019): B(s) = -log D(s), D = sigmoid(logit), on the
    input as given (no normaliser by default)."""
    est = GAEXNovelty(shape, latent_dim=4, hidden=16, channels=CHANNELS)
    assert est.obs_norm is None
    _, x = _data(shape)
    est.eval()
    with torch.no_grad():
        expected = _bce_real(est.discriminator(x)[:, 0])
    torch.testing.assert_close(est.score(x), expected)


def test_gaex_losses_are_the_non_saturating_gan_loss_with_reference_fakes():
    """GAEX losses: D calls states real, G(z) and the reference states
    s + u * std(batch) * eps (log u uniform in log reference_noise) fake; G wants
    G(z) called real."""
    est = GAEXNovelty((6,), latent_dim=4, hidden=16, reference_noise=(1.0, 4.0))
    _, x = _data((6,))
    est.eval()
    torch.manual_seed(3)
    losses = est.loss(x)
    torch.manual_seed(3)  # the draws of GAEXNovelty._loss, in its order
    log_u = torch.empty(5, 1).uniform_(0.0, math.log(4.0))
    eps = torch.randn(5, 6)
    z = torch.randn(5, 4)
    with torch.no_grad():

        def d(s):
            return est.discriminator(s)[:, 0]

        reference = x + log_u.exp() * x.std(unbiased=False) * eps
        fake = est.generator(z)
        expected_d = _bce_real(d(x)).mean() + _bce_fake(d(fake)).mean()
        expected_ref = _bce_fake(d(reference)).mean()
        expected_g = _bce_real(d(fake)).mean()
    torch.testing.assert_close(losses["loss_discriminator"], expected_d)
    torch.testing.assert_close(losses["loss_reference"], expected_ref)
    torch.testing.assert_close(losses["loss_generator"], expected_g)


def _trained_bigan(name, shape):
    """A tiny BiGAN with a fitted normaliser and two training steps, so that its
    EMA scoring copy (the mean of the two steps' weights) differs from the live nets."""
    est = make_estimator(name, shape, latent_dim=4, hidden=16, channels=CHANNELS)
    train, x = _data(shape)
    est.update_normalizer(train)
    trainer = NoveltyTrainer(est, update_normalizer=False)
    trainer.step(train)
    trainer.step(train)
    return est.eval(), train, x


def _f_d(nets, s, z):
    """f_D(s, z): D's last hidden layer, from its image and latent branches."""
    return nets["d_joint"](torch.cat([nets["d_x"](s), nets["d_z"](z)], dim=1))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("name, alpha", [("bigan", 0.9), ("bigan_lg", 1.0), ("bigan_ld", 0.0)])
def test_bigan_score_is_eq4_with_the_ema_networks(name, alpha, shape):
    """Eq. 4 of Liu & Liu: B(s) = alpha ||s - G(E(s))||_1 + (1 - alpha) ||f_D(s, E(s)) -
    f_D(G(E(s)), E(s))||_1, L1 norms averaged over elements, on the normalised s,
    evaluated with the EMA copy; alpha = 0.9 for "bigan", 1 and 0 for the ablations."""
    est, train, x = _trained_bigan(name, shape)
    xn = _normalised(x, train)
    with torch.no_grad():
        ema = est.ema
        z = ema["encoder"](xn)
        rec = ema["generator"](z)
        l_g = _per_sample_mean((xn - rec).abs())
        l_d = (_f_d(ema, xn, z) - _f_d(ema, rec, z)).abs().mean(1)
        live = {k: getattr(est, k) for k in ("encoder", "generator", "d_x", "d_z", "d_joint")}
        live_l_g = _per_sample_mean((xn - live["generator"](live["encoder"](xn))).abs())
    assert l_g.min() > 0 and l_d.min() > 0
    assert not torch.allclose(l_g, live_l_g)  # the EMA copy is not the live networks
    torch.testing.assert_close(est.score(x), alpha * l_g + (1 - alpha) * l_d)
    got_g, got_d = est.components(x)
    torch.testing.assert_close(got_g, l_g)
    torch.testing.assert_close(got_d, l_d)


@pytest.mark.parametrize("shape", SHAPES)
def test_bigan_losses_are_the_bigan_cross_entropies_with_the_live_networks(shape):
    """Eq. 3 (Donahue et al. 2017), on the normalised s and the live networks:
    D's loss calls (s, E(s)) real and (G(z), z) fake, z ~ N(0, I); E/G's
    non-saturating loss is the same cross-entropy with the labels swapped;
    loss_reconstruction = recon_weight * (mean|e| + mean e^2), e = s - G(E(s))."""
    est, train, x = _trained_bigan("bigan", shape)
    xn = _normalised(x, train)
    torch.manual_seed(5)
    losses = est.loss(x)
    torch.manual_seed(5)
    z_fake = torch.randn(x.shape[0], 4)  # the one random draw of BiGANNovelty._loss
    with torch.no_grad():
        nets = {k: getattr(est, k) for k in ("d_x", "d_z", "d_joint")}
        z_real = est.encoder(xn)
        d_real = est.d_out(_f_d(nets, xn, z_real))[:, 0]
        d_fake = est.d_out(_f_d(nets, est.generator(z_fake), z_fake))[:, 0]
        expected_d = _bce_real(d_real).mean() + _bce_fake(d_fake).mean()
        expected_g = _bce_fake(d_real).mean() + _bce_real(d_fake).mean()
        e = xn - est.generator(z_real)
        expected_rec = 300.0 * (e.abs().mean() + (e**2).mean())
    torch.testing.assert_close(losses["loss_discriminator"], expected_d)
    torch.testing.assert_close(losses["loss_generator"], expected_g)
    torch.testing.assert_close(losses["loss_reconstruction"], expected_rec)


@pytest.mark.parametrize("shape", SHAPES)
def test_bigan_joint_step_takes_both_gradients_from_one_forward_pass(shape):
    """NoveltyTrainer(joint_step=True): D's gradient of its cross-entropy and E/G's
    of theirs plus the cycle term, both from one forward pass with the weights
    before the step, each clipped to norm 10, then one Adam step per group
    (betas 0.5, 0.999; D 2e-5, E/G 1.5e-3). The alternating default steps E/G
    against the D its step left, so its E/G weights differ."""
    est = make_estimator("bigan", shape, latent_dim=4, hidden=16, channels=CHANNELS, ema_decay=0.0)
    train, _ = _data(shape)
    est.update_normalizer(train)
    ref, alternating = copy.deepcopy(est), copy.deepcopy(est)
    torch.manual_seed(7)
    NoveltyTrainer(est, update_normalizer=False, joint_step=True).step(train)
    torch.manual_seed(7)
    NoveltyTrainer(alternating, update_normalizer=False).step(train)

    torch.manual_seed(7)
    losses = ref.train().loss(train)
    groups = ref.param_groups()
    (d_params, _), (eg_params, _) = groups["discriminator"], groups["generator"]
    g_d = torch.autograd.grad(losses["loss_discriminator"], d_params, retain_graph=True)
    g_eg = torch.autograd.grad(losses["loss_generator"] + losses["loss_reconstruction"], eg_params)
    for params, grads, lr in ((d_params, g_d, 2e-5), (eg_params, g_eg, 1.5e-3)):
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        scale = min(1.0, 10.0 / (float(norm) + 1e-6))
        for p, g in zip(params, grads):
            p.grad = g * scale
        torch.optim.Adam(params, lr=lr, betas=(0.5, 0.999)).step()
    got, want, alt = est.state_dict(), ref.state_dict(), alternating.state_dict()
    for k in want:
        torch.testing.assert_close(got[k], want[k], msg=k)
    eg_keys = [k for k in want if k.startswith(("encoder.", "generator."))]
    assert any(not torch.allclose(alt[k], want[k]) for k in eg_keys)


@pytest.mark.parametrize("joint_step", [False, True])
def test_bfloat16_step_is_the_float32_step_within_bfloat16_rounding(joint_step):
    """NoveltyTrainer(compute_dtype=bfloat16): the loss terms computed under
    autocast from the same weights, logged in float32 within 2 % of the float32
    step's; the weights, their gradients and Adam's state stay float32, and the
    step agrees: Adam's first step moves each weight by lr times the sign of its
    gradient, so a gradient entry near 0 may flip, and nearly all may not."""
    shape = (1, 20, 20)
    est = make_estimator("bigan", shape, latent_dim=4, hidden=16, channels=CHANNELS, ema_decay=0.0)
    train, _ = _data(shape)
    est.update_normalizer(train)
    before, exact = copy.deepcopy(est), copy.deepcopy(est)
    torch.manual_seed(7)
    logs = NoveltyTrainer(est, update_normalizer=False, joint_step=joint_step, compute_dtype=torch.bfloat16).step(train)
    torch.manual_seed(7)
    want = NoveltyTrainer(exact, update_normalizer=False, joint_step=joint_step).step(train)
    assert logs.keys() == want.keys() and logs != want  # bfloat16 really computed them
    for k in ("loss_discriminator", "loss_generator", "loss_reconstruction"):
        assert logs[k] == pytest.approx(want[k], rel=0.02), k
    got, ref, start = est.state_dict(), exact.state_dict(), before.state_dict()
    agree = total = 0
    for k, v in got.items():
        assert v.dtype == ref[k].dtype, k
        if v.is_floating_point():
            moved = ref[k] != start[k]
            agree += int(((v - start[k]).sign() == (ref[k] - start[k]).sign())[moved].sum())
            total += int(moved.sum())
    assert total > 1000 and agree / total >= 0.95


def test_trainer_compute_dtype_other_than_float32_or_bfloat16_is_refused():
    with pytest.raises(ValueError, match="compute_dtype must be None, torch.float32 or torch.bfloat16"):
        NoveltyTrainer(make_estimator("rnd", (6,), hidden=8), compute_dtype=torch.float16)


def test_joint_step_refuses_groups_that_share_a_parameter():
    est = make_estimator("rnd", (6,), hidden=8)
    shared = est.param_groups()["predictor"]
    est.param_groups = lambda: {"a": shared, "b": shared}
    with pytest.raises(ValueError, match="joint_step=True needs disjoint parameter groups.*share a parameter"):
        NoveltyTrainer(est, joint_step=True)


def _eq5(novelty, reward, **kwargs):
    batch = TensorDict({"next": {"novelty": novelty.view(-1, 1), "reward": reward.view(-1, 1)}}, [novelty.numel()])
    return IntrinsicRewardNorm(**kwargs)(batch)["next", "intrinsic_reward"].view(-1).double()


def test_intrinsic_reward_sigma_is_floored_at_min_std():
    """Eq. 5, r_i = (B - mu(B) + mu(r_e)) / max(sigma(B), min_std): constant novelty
    (sigma = 0) gives mu(r_e) / min_std, finite, instead of inf; a sigma below the
    floor is raised to it, one above it is kept."""
    reward = torch.tensor([0.0, 1.0, 0.25, 0.75])  # mu(r_e) = 0.5
    constant = torch.full((4,), 0.75)
    torch.testing.assert_close(_eq5(constant, reward, min_std=0.01), torch.full((4,), 50.0, dtype=torch.float64))
    torch.testing.assert_close(_eq5(constant, reward), torch.full((4,), 5e5, dtype=torch.float64))  # default 1e-6
    # sigma(B) = 0.001 (B = 1 +- 0.001): floored at 0.01
    small = torch.tensor([0.999, 1.001, 0.999, 1.001], dtype=torch.float64)
    torch.testing.assert_close(_eq5(small, reward, min_std=0.01), (small - 1.0 + 0.5) / 0.01, rtol=1e-5, atol=1e-5)
    # sigma(B) = 2 (B = 1 +- 2): above the floor, kept
    wide = torch.tensor([-1.0, 3.0, -1.0, 3.0])
    torch.testing.assert_close(_eq5(wide, reward, min_std=0.01), (wide.double() - 1.0 + 0.5) / 2.0)
