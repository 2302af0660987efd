import pytest
import torch
from tensordict import TensorDict

from torchrl_adventurer.objectives import DualGAE, dual_gae


def _loop_gae(r, v, nv, done, term, gamma, lmbda):
    """CleanRL-style reverse loop over the time axis (dim 1) of [N, T] tensors."""
    adv = torch.zeros_like(r)
    last = torch.zeros(r.shape[0])
    for t in reversed(range(r.shape[1])):
        delta = r[:, t] + gamma * nv[:, t] * (1 - term[:, t]) - v[:, t]
        last = delta + gamma * lmbda * (1 - done[:, t]) * last
        adv[:, t] = last
    return adv


def _batch(N=3, T=20, seed=0):
    g = torch.Generator().manual_seed(seed)

    def r():
        return torch.randn(N, T, 1, generator=g)

    done = torch.rand(N, T, 1, generator=g) < 0.15
    term = done & (torch.rand(N, T, 1, generator=g) < 0.5)  # some ends are truncations
    return r(), r(), r(), r(), r(), r(), done, term


def test_dual_gae_matches_plain_loop_both_streams():
    re_, ri, ve, nve, vi, nvi, done, term = _batch()
    out = dual_gae(re_, ri, ve, nve, vi, nvi, done, term, gamma_ext=0.999, gamma_int=0.99, lmbda=0.95, beta=0.3)

    def sq(x):
        return x.squeeze(-1).float()

    adv_e = _loop_gae(sq(re_), sq(ve), sq(nve), sq(done), sq(term), 0.999, 0.95)
    zeros = torch.zeros_like(sq(done))
    adv_i = _loop_gae(sq(ri), sq(vi), sq(nvi), zeros, zeros, 0.99, 0.95)  # non-episodic
    torch.testing.assert_close(out["advantage_ext"].squeeze(-1), adv_e)
    torch.testing.assert_close(out["advantage_int"].squeeze(-1), adv_i)
    torch.testing.assert_close(out["advantage"].squeeze(-1), adv_e + 0.3 * adv_i)
    torch.testing.assert_close(out["value_target_ext"], out["advantage_ext"] + ve)
    torch.testing.assert_close(out["value_target_int"], out["advantage_int"] + vi)


def test_episodic_intrinsic_option_stops_at_episode_ends():
    re_, ri, ve, nve, vi, nvi, done, term = _batch(seed=1)
    out = dual_gae(re_, ri, ve, nve, vi, nvi, done, term, episodic_intrinsic=True, gamma_int=0.9, lmbda=0.8)

    def sq(x):
        return x.squeeze(-1).float()

    adv_i = _loop_gae(sq(ri), sq(vi), sq(nvi), sq(done), sq(term), 0.9, 0.8)
    torch.testing.assert_close(out["advantage_int"].squeeze(-1), adv_i)


@pytest.mark.parametrize(
    "mode, expected",
    [
        # gamma 0.5, lambda 1, r_int = 1 each step, V_int = 0, V_int(next) = 4 at the step that ends the episode
        (False, [2.75, 3.5, 1.0]),  # carried on: the end's step takes 0.5 * 4 and the next episode's A (1)
        (True, [1.5, 1.0, 1.0]),  # stopped like the extrinsic stream: a terminated end is worth nothing after it
        ("bootstrap", [2.5, 3.0, 1.0]),  # stopped, valued by V_int of its last state: 1 + 0.5 * 4, nothing carried
    ],
)
def test_the_intrinsic_stream_at_an_episode_end(mode, expected):
    one = torch.ones(1, 3, 1)
    zero = torch.zeros(1, 3, 1)
    nvi = torch.tensor([0.0, 4.0, 0.0]).view(1, 3, 1)
    end = torch.tensor([False, True, False]).view(1, 3, 1)
    out = dual_gae(zero, one, zero, zero, zero, nvi, end, end, gamma_int=0.5, lmbda=1.0, episodic_intrinsic=mode)
    torch.testing.assert_close(out["advantage_int"].flatten(), torch.tensor(expected))


def test_an_unknown_episodic_intrinsic_mode_is_refused():
    z = torch.zeros(1, 2, 1)
    with pytest.raises(ValueError, match="episodic_intrinsic must be one of"):
        dual_gae(z, z, z, z, z, z, z.bool(), z.bool(), episodic_intrinsic="stop")
    with pytest.raises(ValueError, match="episodic_intrinsic must be one of"):
        DualGAE(None, episodic_intrinsic="stop")


def test_keyed_module_runs_value_network_and_feeds_clip_ppo_loss():
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.modules import ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss

    from torchrl_adventurer.models import make_dual_critic

    N, T, D = 2, 16, 5
    critic = make_dual_critic(torch.nn.Linear(D, 2), ["observation"])
    re_, ri, *_, done, term = _batch(N, T)
    obs = torch.randn(N, T, D)
    td = TensorDict(
        {
            "observation": obs,
            "action": torch.rand(N, T, 1) * 2 - 1,
            "action_log_prob": torch.zeros(N, T),
            "next": {
                "observation": torch.randn(N, T, D),
                "reward": re_,
                "intrinsic_reward": ri,
                "done": done,
                "terminated": term,
            },
        },
        [N, T],
    )
    gae = DualGAE(critic, beta=0.5)
    gae(td)
    with torch.no_grad():
        ref = dual_gae(
            re_,
            ri,
            critic(td.select("observation").clone())["state_value_ext"],
            critic(td["next"].select("observation").clone())["state_value_ext"],
            critic(td.select("observation").clone())["state_value_int"],
            critic(td["next"].select("observation").clone())["state_value_int"],
            done,
            term,
            beta=0.5,
        )
    torch.testing.assert_close(td["advantage"], ref["advantage"])
    assert td["value_target"].shape == (N, T, 2)

    net = torch.nn.Sequential(torch.nn.Linear(D, 2), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    loss = ClipPPOLoss(actor, critic, normalize_advantage=False)
    out = loss(td.reshape(-1))
    assert torch.isfinite(out["loss_critic"]) and out["loss_critic"] > 0
    out["loss_critic"].backward()
    assert critic.module.net.weight.grad.abs()[1].sum() > 0  # the intrinsic head is trained too


def test_shifted_next_values_equal_the_full_pass_on_a_collector_batch():
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv, SerialEnv, StepCounter, TransformedEnv

    from torchrl_adventurer.models import make_dual_critic

    env = TransformedEnv(
        SerialEnv(2, lambda: GymEnv("Pendulum-v1")), StepCounter(max_steps=7)
    )  # truncations inside the batch
    collector = Collector(env, None, frames_per_batch=2 * 20, total_frames=2 * 20)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["next", "truncated"].any()
    batch["next", "intrinsic_reward"] = torch.rand_like(batch["next", "reward"])
    critic = make_dual_critic(
        torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)), ["observation"]
    )
    calls = []
    critic.register_forward_hook(lambda module, args, out: calls.append(out.numel()))
    full = DualGAE(critic)(batch.clone())
    n_full = sum(calls)
    calls.clear()
    shifted = DualGAE(critic, shifted=True)(batch.clone())
    assert sum(calls) < 0.7 * n_full  # the "next" pass ran only where needed
    for key in ("advantage", "value_target", ("next", "state_value_ext"), ("next", "state_value_int")):
        torch.testing.assert_close(shifted[key], full[key])


def _ppo_setup(N=2, T=16, D=5, seed=0):
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.modules import ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss

    from torchrl_adventurer.models import make_dual_critic

    torch.manual_seed(seed)
    critic = make_dual_critic(torch.nn.Linear(D, 2), ["observation"])
    re_, ri, *_, done, term = _batch(N, T, seed)
    td = TensorDict(
        {
            "observation": torch.randn(N, T, D),
            "action": torch.rand(N, T, 1) * 2 - 1,
            "action_log_prob": torch.zeros(N, T),
            "next": {
                "observation": torch.randn(N, T, D),
                "reward": re_,
                "intrinsic_reward": ri,
                "done": done,
                "terminated": term,
            },
        },
        [N, T],
    )
    net = torch.nn.Sequential(torch.nn.Linear(D, 2), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    return ClipPPOLoss(actor, critic, normalize_advantage=False), critic, td


def test_clip_ppo_loss_takes_dual_gae_as_its_value_estimator():
    # as a loss takes TorchRL's GAE: it runs the estimator on a batch that has no advantage yet
    from torchrl.objectives.value import ValueEstimatorBase

    loss, critic, td = _ppo_setup()
    loss.value_estimator = DualGAE(critic)  # attribute assignment is filed as a submodule: ignored
    assert not isinstance(loss.value_estimator, DualGAE)
    est = DualGAE.for_loss(loss, beta=0.5, gamma_int=0.9).attach(loss)
    assert isinstance(est, ValueEstimatorBase) and est.value_network is critic and loss.value_estimator is est
    calls = []
    est.register_forward_hook(lambda module, args, out: calls.append(out["advantage"].clone()))
    out = loss(td.clone())
    ref = DualGAE(critic, beta=0.5, gamma_int=0.9)(td.clone())
    assert len(calls) == 1
    torch.testing.assert_close(calls[0], ref["advantage"])
    # the critic term regresses [V_ext, V_int] on DualGAE's [ext, int] targets
    with torch.no_grad():
        v = critic(td.select("observation").clone())["state_value"]
    assert v.shape == ref["value_target"].shape == (2, 16, 2)
    torch.testing.assert_close(ref["value_target"], torch.cat([ref["value_target_ext"], ref["value_target_int"]], -1))
    assert loss.loss_critic_type == "smooth_l1"
    expected = loss.critic_coeff * torch.nn.functional.smooth_l1_loss(v, ref["value_target"], reduction="none").mean()
    torch.testing.assert_close(out["loss_critic"].detach(), expected)
    with pytest.raises(TypeError, match="not a TorchRL LossModule"):
        est.attach(torch.nn.Linear(1, 1))


def test_set_keys_and_hyper_parameter_buffers():
    _, critic, td = _ppo_setup(seed=1)
    td["next", "bonus"] = td["next"].pop("intrinsic_reward")
    est = DualGAE(critic, gamma_ext=0.97)
    est.set_keys(intrinsic_reward="bonus", advantage="adv")
    assert ("next", "bonus") in est.in_keys and "adv" in est.out_keys
    out = est(td.clone())
    assert "adv" in out.keys() and "advantage" not in out.keys()
    assert {
        k: float(v) for k, v in est.state_dict().items() if k in ("gamma_ext", "gamma_int", "lmbda", "beta")
    } == pytest.approx({"gamma_ext": 0.97, "gamma_int": 0.99, "lmbda": 0.95, "beta": 0.3})
    with pytest.raises(ValueError, match="gamma_int must lie in"):
        DualGAE(critic, gamma_int=1.5)


def test_a_flat_batch_across_envs_is_refused():
    _, critic, td = _ppo_setup(seed=2)
    td["collector", "traj_ids"] = torch.arange(2).unsqueeze(1).expand(2, 16).clone()
    td["next", "done"][:, -1] = False  # env 0's last step is no episode end
    with pytest.raises(ValueError, match=r"\[num_envs, T\] batch"):
        DualGAE(critic)(td.reshape(-1))
    DualGAE(critic)(td.clone())  # the [num_envs, T] layout is fine


def _critic_batch(N=2, T=12, D=5):
    from torchrl_adventurer.models import make_dual_critic

    critic = make_dual_critic(torch.nn.Linear(D, 2), ["observation"])
    re_, ri, *_, done, term = _batch(N, T)
    nxt = {"observation": torch.randn(N, T, D), "reward": re_, "intrinsic_reward": ri, "done": done, "terminated": term}
    return critic, TensorDict({"observation": torch.randn(N, T, D), "next": nxt}, [N, T])


def test_params_and_target_params_value_the_states_as_torchrl_gae_does():
    critic, td = _critic_batch()
    live = DualGAE(critic)(td.clone())["value_target"]
    params = TensorDict.from_module(critic).detach().clone()
    zeros = params.apply(torch.zeros_like)  # a critic that values every state at 0
    gae = DualGAE(critic)
    torch.testing.assert_close(gae(td.clone(), params=params)["value_target"], live)
    # V(s) and V(s') both 0: the targets are the rewards' advantages over 0, i.e. the GAE of the rewards alone
    both = gae(td.clone(), params=zeros)
    assert torch.count_nonzero(both["state_value_ext"]) == 0
    next_only = gae(td.clone(), target_params=zeros)  # V(s') = 0, V(s) the live critic's
    assert torch.count_nonzero(next_only["next", "state_value_ext"]) == 0
    assert not torch.allclose(next_only["value_target"], live) and torch.count_nonzero(next_only["state_value_ext"]) > 0
    torch.testing.assert_close(gae.value_estimate(td.clone()), live)  # TorchRL's value_estimate: the [ext, int] targets


def test_gradients_flow_only_when_differentiable():
    critic, td = _critic_batch()
    assert not DualGAE(critic)(td.clone())["advantage"].requires_grad
    out = DualGAE(critic, differentiable=True)(td.clone())
    assert out["value_target"].requires_grad
    out["advantage"].sum().backward()
    assert critic.module.net.weight.grad.abs().sum() > 0
    with torch.no_grad():  # the caller's gradient mode wins, as for TorchRL's estimators
        assert not DualGAE(critic, differentiable=True)(td.clone())["advantage"].requires_grad
