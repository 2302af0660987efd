"""Issue 4: RND, VAE, GAEX and the BiGAN ablations behind one protocol."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from torchrl_adventurer.envs import IntrinsicReturnNorm, NoveltyTransform
from torchrl_adventurer.novelty import (
    GAEXNovelty,
    NoveltyTrainer,
    RNDNovelty,
    VAENovelty,
    estimator_names,
    make_estimator,
)
from torchrl_adventurer.validation import auroc

NAMES = ["bigan", "bigan_lg", "bigan_ld", "rnd", "vae", "gaex"]


def test_registry_lists_all_six():
    assert set(NAMES) <= set(estimator_names())


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", [(4, 84, 84), (31,)])
def test_make_estimator_for_images_and_vectors(name, shape):
    est = make_estimator(name, shape)
    obs = torch.randint(0, 256, (3, *shape), dtype=torch.uint8) if len(shape) == 3 else torch.randn(3, *shape)
    s = est.score(obs)
    assert s.shape == (3,) and torch.isfinite(s).all()
    logs = NoveltyTrainer(est).step(obs)
    assert all(torch.isfinite(torch.tensor(v)) for v in logs.values())
    clone = make_estimator(name, shape)
    clone.load_state_dict(est.state_dict())
    torch.testing.assert_close(clone.score(obs), est.score(obs), rtol=1e-4, atol=1e-5)


# measured (seed 0, 200 steps): rnd, bigan, bigan_lg, bigan_ld 1.000, vae 0.994, gaex 0.986
@pytest.mark.parametrize(
    "name, bound",
    [("rnd", 0.98), ("vae", 0.97), ("gaex", 0.95), ("bigan", 0.98), ("bigan_lg", 0.98), ("bigan_ld", 0.98)],
)
def test_vector_estimators_find_off_plane_states_novel(name, bound):
    torch.manual_seed(0)
    basis = torch.randn(3, 31)
    familiar, novel = torch.randn(2500, 3) @ basis, torch.randn(500, 31)
    est = make_estimator(name, (31,))
    NoveltyTrainer(est).fit(familiar[:2000], steps=200, batch_size=64, generator=torch.Generator().manual_seed(0))
    assert auroc(est.score(familiar[2000:]), est.score(novel)) >= bound


# Measured over init seeds 0-2: RND and the VAE at 50 steps, AUROC 1.0 against mirrored frames and against
# Breakout; GAEX at 110 steps, >= 0.998 against mirrored frames (0.90-0.97 at 50), 1.0 against Breakout
@pytest.mark.parametrize("name, steps", [("rnd", 50), ("vae", 50), ("gaex", 110)])
def test_image_estimators_on_montezuma_frames(name, steps, atari_frames):
    est = make_estimator(name, (1, 84, 84))
    NoveltyTrainer(est).fit(
        atari_frames["train"], steps=steps, batch_size=64, generator=torch.Generator().manual_seed(0)
    )
    heldout = atari_frames["heldout"]
    familiar = est.score(heldout)
    assert auroc(familiar, est.score(heldout.flip(-1))) >= 0.9
    assert auroc(familiar, est.score(atari_frames["other"])) >= 0.9


@pytest.mark.parametrize("name", NAMES)
def test_every_estimator_plugs_into_novelty_transform(name):
    env = ContinuousActionVecMockEnv()
    shape = tuple(env.observation_spec["observation"].shape[-1:])
    env = TransformedEnv(env, NoveltyTransform(make_estimator(name, shape, hidden=16, latent_dim=4)))
    check_env_specs(env)


def test_rnd_target_is_frozen_and_only_the_predictor_trains():
    est = RNDNovelty((31,), hidden=32, latent_dim=8)
    target = [p.clone() for p in est.target.parameters()]
    NoveltyTrainer(est).fit(torch.randn(256, 31), steps=5)
    assert all(torch.equal(a, b) for a, b in zip(target, est.target.parameters()))
    assert not any(p.requires_grad for p in est.target.parameters())
    assert est.obs_norm.mean.shape == (31,)  # per feature; per pixel for images
    assert RNDNovelty((1, 84, 84), latent_dim=8, hidden=8).obs_norm.mean.shape == (1, 84, 84)


def test_vae_and_gaex_loss_terms():
    assert set(VAENovelty((8,)).loss(torch.randn(4, 8)).keys()) == {"loss_reconstruction", "loss_kl"}
    assert list(NoveltyTrainer(GAEXNovelty((8,))).groups) == ["discriminator", "generator"]


def _walk_filter_by_hand(b, gamma):
    state, out = torch.zeros(b.shape[0], dtype=torch.float64), []
    for t in range(b.shape[1]):
        state = gamma * state + b[:, t].double()
        out.append(state)
    return torch.stack(out, 1)


def test_rnd_return_norm_walks_time_not_envs():
    g = torch.Generator().manual_seed(0)
    norm = IntrinsicReturnNorm(gamma=0.9)
    first, second = torch.rand(3, 10, generator=g), torch.rand(3, 10, generator=g)
    first[1] = 0.0  # env 1 never novel: its filter must stay at 0 (CleanRL #360 mixed envs)
    for b in (first, second):
        out = norm(TensorDict({"next": {"novelty": b.unsqueeze(-1)}}, [3, 10]))["next", "intrinsic_reward"]
    returns = _walk_filter_by_hand(torch.cat([first, second], 1), 0.9)
    assert returns[1, 9] == 0.0  # env 1 got no novelty in the first batch, whatever the other envs got
    torch.testing.assert_close(norm.filter_state, returns[:, -1])
    std = returns.reshape(-1).std(unbiased=False)
    torch.testing.assert_close(out.squeeze(-1).double(), second.double() / std, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="envs before"):
        norm(TensorDict({"next": {"novelty": torch.ones(2, 4, 1)}}, [2, 4]))
