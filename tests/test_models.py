"""make_models: the PPO loss runs the shared Atari trunk once per minibatch."""

import pytest
import torch
from torchrl.objectives import ClipPPOLoss

from torchrl_adventurer.envs.factory import make_env
from torchrl_adventurer.models import ImageTrunk, make_models
from torchrl_adventurer.objectives import DualGAE


def _losses_and_grads(loss_fn, td, params, keys=("loss_objective", "loss_critic", "loss_entropy")):
    for p in params:
        p.grad = None
    out = loss_fn(td.clone())
    sum(out[k] for k in keys).backward()
    return out, [None if p.grad is None else p.grad.clone() for p in params]


def test_shared_trunk_loss_equals_the_two_pass_loss():
    env = make_env("montezuma", num_envs=2, seed=0)
    actor, critic, loss_critic = make_models(env.observation_spec, env.action_spec, image_key="pixels")
    with torch.no_grad():
        td = env.rollout(8, actor)
    env.close()
    td["next", "intrinsic_reward"] = torch.rand_like(td["next", "reward"])
    DualGAE(critic, beta=0.3)(td)
    # the trunk's features must come from the loss's own actor pass, not from the batch
    td = td.reshape(-1).exclude("hidden", ("next", "hidden"))
    params = list(actor.parameters()) + list(loss_critic.parameters())
    trunk = list(actor.module[0].parameters())

    calls = []
    actor.module[0].register_forward_hook(lambda *_: calls.append(1))
    out_two, g_two = _losses_and_grads(ClipPPOLoss(actor, critic, normalize_advantage=False), td, params)
    assert len(calls) == 2
    out_one, g_one = _losses_and_grads(ClipPPOLoss(actor, loss_critic, normalize_advantage=False), td, params)
    assert len(calls) == 3  # one trunk pass for actor and critic
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(out_one[key], out_two[key])
    for a, b in zip(g_one, g_two):
        torch.testing.assert_close(a, b)

    # the critic loss alone reaches the trunk through the actor's features
    _, g_critic = _losses_and_grads(
        ClipPPOLoss(actor, loss_critic, normalize_advantage=False), td, trunk, keys=("loss_critic",)
    )
    assert all(g is not None and g.abs().sum() > 0 for g in g_critic)


def test_robotics_models_have_separate_critic():
    env = make_env("fetch_pick_and_place", seed=0)
    models = make_models(env.observation_spec, env.action_spec, image_key=None)
    env.close()
    assert models.loss_critic is models.critic
    assert not set(map(id, models.actor.parameters())) & set(map(id, models.critic.parameters()))


def test_policy_obs_norm_is_one_normaliser_that_actor_and_critic_share():
    from torchrl_adventurer.models import observation_norms

    env = make_env("fetch_pick_and_place", seed=0)
    models = make_models(env.observation_spec, env.action_spec, image_key=None, obs_norm=True)
    torch.manual_seed(0)
    td = env.rollout(40)
    env.close()
    (norm,) = observation_norms(models.actor)
    assert observation_norms(models.critic) == [norm]
    obs = td["observation"]
    before = models.critic(td.clone())["state_value"]
    norm.update(obs)
    # what the MLPs now see: each feature standardised by the batch's own statistics, clipped to +-5
    want = ((obs - obs.mean(0)) / (obs.var(0, unbiased=False) + 1e-8).sqrt()).clamp(-5, 5)
    moving = obs.std(0) > 1e-3
    assert moving.sum() >= 3 and torch.allclose(norm(obs)[:, moving], want[:, moving], atol=1e-3)
    after = models.critic(td.clone())["state_value"]
    assert not torch.allclose(before, after)  # the critic reads the normalised observation
    # the statistics go with the weights: a state_dict round trip carries them to a fresh copy
    fresh = make_models(env.observation_spec, env.action_spec, image_key=None, obs_norm=True)
    fresh.critic.load_state_dict(models.critic.state_dict())
    assert torch.equal(fresh.critic(td.clone())["state_value"], after)
    assert observation_norms(make_models(env.observation_spec, env.action_spec, image_key=None).actor) == []


def test_policy_scale_parameter_is_one_learned_scale_per_action_dimension_whatever_the_state():
    env = make_env("fetch_pick_and_place", seed=0)
    torch.manual_seed(0)
    td = env.rollout(20)
    env.close()
    actor = make_models(env.observation_spec, env.action_spec, image_key=None, policy_scale="parameter").actor
    (scale,) = [p for name, p in actor.named_parameters() if name.endswith("state_independent_scale")]
    assert scale.shape == env.action_spec.shape[-1:] and torch.equal(scale, torch.zeros_like(scale))
    dist = actor.get_dist(td.clone())
    assert torch.allclose(dist.scale, torch.ones_like(dist.scale))  # exp(0): scale 1 at the start, every state
    with torch.no_grad():
        scale.copy_(torch.tensor([0.0, -1.0, -2.0, -3.0]))
    want = torch.tensor([0.0, -1.0, -2.0, -3.0]).exp().expand(20, 4)
    assert torch.allclose(actor.get_dist(td.clone()).scale, want)  # the state does not move it
    state = make_models(env.observation_spec, env.action_spec, image_key=None).actor.get_dist(td.clone()).scale
    assert not torch.allclose(state[0], state[-1])  # the default: the MLP's output, one scale per state
    # the trunk draws its initial weights first, whatever the head: a fixed seed gives the policy it gave before
    for policy_scale in ("state", "parameter"):
        torch.manual_seed(0)
        net = make_models(env.observation_spec, env.action_spec, image_key=None, policy_scale=policy_scale).actor
        torch.manual_seed(0)
        first = torch.nn.Linear(env.observation_spec["observation"].shape[-1], 256)
        assert torch.equal(next(net.parameters()), first.weight), policy_scale
    with pytest.raises(ValueError, match="policy_scale='fixed': expected 'state' or 'parameter'"):
        make_models(env.observation_spec, env.action_spec, image_key=None, policy_scale="fixed")


def test_bfloat16_trunk_returns_float32_features_close_to_the_float32_trunks():
    """ImageTrunk(compute_dtype=bfloat16): the same weights, the convs under
    autocast; float32 features within bfloat16's rounding of the float32 trunk's,
    and float32 gradients on the float32 weights."""
    torch.manual_seed(0)
    exact = ImageTrunk((4, 84, 84))
    half = ImageTrunk((4, 84, 84), compute_dtype=torch.bfloat16)
    half.load_state_dict(exact.state_dict())
    frames = torch.randint(0, 256, (8, 4, 84, 84), dtype=torch.uint8)
    want, got = exact(frames), half(frames)
    assert got.dtype == torch.float32 and got.shape == want.shape
    assert not torch.equal(got, want)  # bfloat16 really computed it
    assert (got - want).abs().max() <= 0.02 * want.abs().max()
    got.sum().backward()
    assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in half.parameters())


def test_compute_dtype_other_than_float32_or_bfloat16_is_refused():
    with pytest.raises(ValueError, match="compute_dtype must be None, torch.float32 or torch.bfloat16"):
        ImageTrunk((4, 84, 84), compute_dtype=torch.float16)


def test_make_models_gives_the_trunk_its_compute_dtype():
    env = make_env("montezuma", num_envs=2, seed=0)
    actor, critic, _ = make_models(
        env.observation_spec, env.action_spec, image_key="pixels", compute_dtype=torch.bfloat16
    )
    with torch.no_grad():
        td = env.rollout(3, actor)
    env.close()
    (trunk,) = [m for m in actor.modules() if isinstance(m, ImageTrunk)]
    assert trunk.compute_dtype is torch.bfloat16
    assert td["action_log_prob"].dtype == torch.float32 and td["logits"].dtype == torch.float32
    assert td["hidden"].dtype == torch.float32


def _constant_policy(action: int, one_hot: int | None = None):
    """A policy that always takes ``action`` (an index, or one-hot over ``one_hot`` actions)."""
    from tensordict.nn import TensorDictModule

    def act(obs):
        index = torch.full(obs.shape[:-3], action, dtype=torch.long)
        return index if one_hot is None else torch.nn.functional.one_hot(index, one_hot)

    return TensorDictModule(act, in_keys=["pixels"], out_keys=["action"])


def test_explore_from_memory_draws_actions_only_for_the_episodes_from_memory():
    from tensordict import TensorDict
    from torchrl.data import Categorical, Composite, OneHot

    from torchrl_adventurer.models import ExploreFromMemory

    flag = torch.tensor([[False], [True], [False], [True]])
    td = TensorDict(pixels=torch.zeros(4, 3, 2, 2), reset_from_memory=flag, batch_size=[4])
    explore = ExploreFromMemory(_constant_policy(2), Composite(action=Categorical(7, shape=(4,)), shape=(4,)))
    draws = torch.stack([explore(td.clone())["action"] for _ in range(700)])  # [700, 4]
    assert (draws[:, [0, 2]] == 2).all()  # the policy's own action where the episode started at the env's start
    counts = torch.bincount(draws[:, [1, 3]].reshape(-1), minlength=7)
    assert counts.min() >= 140  # uniform over 7 actions: 200 each of 1,400 draws (4.4 sigma above 140)

    # a one-hot spec, unbatched (drawn for the tensordict's batch): one-hot draws where the flag is set
    hot = ExploreFromMemory(_constant_policy(0, one_hot=7), Composite(action=OneHot(7)))
    out = hot(td.clone())["action"]
    assert out.shape == (4, 7) and (out.sum(-1) == 1).all() and (out[[0, 2]].argmax(-1) == 0).all()

    with pytest.raises(KeyError, match="put ResetToNovelState on the env"):
        explore(td.exclude("reset_from_memory"))
    with pytest.raises(ValueError, match=r"batch shape \(3,\) is not the end of the tensordict's \(4,\)"):
        ExploreFromMemory(_constant_policy(2), Composite(action=Categorical(7, shape=(3,)), shape=(3,)))(td.clone())
    with pytest.raises(TypeError, match="pass env.full_action_spec"):
        ExploreFromMemory(_constant_policy(2), Categorical(7))
