"""TorchRL's transform contract for every transform of ``torchrl_adventurer.envs``.

Modelled on pytorch/rl ``test/transforms/_transforms_common.py`` (``TransformBase``): a transformed env
passes ``check_env_specs`` on its own, inside ``SerialEnv`` / ``ParallelEnv`` sub-envs and over them;
the transform works without an env, inside a ``Compose``, before a model, on a replay-buffer batch; it
inverts (or passes through unchanged); its ``state_dict`` round-trips. Only the cases the other files of
``tests/envs`` leave out are here:

* ``test_intrinsic.py``: NoveltyTransform and IntrinsicRewardNorm on one mock env, in Serial/ParallelEnv
  sub-envs, forward on a batch, Eq. 5 over batches, freeze and state_dict of IntrinsicRewardNorm.
* ``test_composition.py``: estimator copies in forked / spawned workers, key collisions, AreaResize on Atari.
* ``test_episodic.py``: EpisodicNovelty on single / serial / parallel / vector envs and on collected batches;
  CombinedNovelty's product and sum on a batch.
* ``test_resettable.py``, ``test_reset_share.py``: EnvSnapshot and ResetToNovelState on Fetch, ALE, a SerialEnv
  and a ParallelEnv of Fetch sub-envs, and their errors.

A case that does not apply (no inverse, a batch-only or env-only transform) is asserted as TorchRL's
contract expects: ``inv`` passes the data through, the input spec is untouched, or a clear error.
"""

import functools
import io

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from torchrl_adventurer.envs import (
    AreaResize,
    CombinedNovelty,
    EnvSnapshot,
    EpisodicNovelty,
    IntrinsicReturnNorm,
    IntrinsicRewardNorm,
    NoveltyMemory,
    NoveltyTransform,
    ResetToNovelState,
    SnapshotError,
)
from torchrl_adventurer.envs.factory import make_single_env
from torchrl_adventurer.envs.snapshot import decode_state, restore
from torchrl_adventurer.novelty import make_estimator

RIDGE = 0.5
PIXELS = (3, 28, 28)  # MiniGrid's "pixels", uint8


# ------------------------------------------------------------------ builders (module level: picklable)
def _pixel_estimator(shape=PIXELS):
    return make_estimator("rnd", shape, latent_dim=8, hidden=16, channels=(8, 8, 8))


def _vector_estimator():
    return make_estimator("rnd", (7,), hidden=8, latent_dim=4)  # ContinuousActionVecMockEnv's 7-d observation


def _minigrid(**kwargs):
    return make_single_env("multiroom", **kwargs)


def _mock():
    return ContinuousActionVecMockEnv()


def _constant(obs):
    """The same embedding ``[1, 1]`` for every observation: a repeated state, ``b = 2 / (ridge + 2 k)``."""
    return torch.ones(obs.shape[0], 2)


class _Mean(nn.Module):
    """A picklable embedding of MiniGrid frames: the mean of each channel."""

    def forward(self, obs):
        return obs.float().mean((-1, -2)) / 255


def _norm(kind):
    return IntrinsicRewardNorm() if kind == "eq5" else IntrinsicReturnNorm(gamma=0.9)


def _mock_with_norm(kind):
    """A sub-env scoring its own novelty (the estimator is built in the worker) and normalising it."""
    return TransformedEnv(_mock(), Compose(NoveltyTransform(_vector_estimator()), _norm(kind)))


def _minigrid_snapshot(**kwargs):
    return TransformedEnv(_minigrid(**kwargs), EnvSnapshot())


def _minigrid_resized(out_key):
    return TransformedEnv(_minigrid(), AreaResize(84, in_keys=["pixels"], out_keys=[out_key]))


def _resettable_minigrid(capacity=3, epoch_length=6):
    """MiniGrid with the resettable premise: EnvSnapshot first, the novelty, then ResetToNovelState."""
    memory = NoveltyMemory(capacity, epoch_length=epoch_length, seed=0)
    transforms = Compose(
        EnvSnapshot(),
        NoveltyTransform(_pixel_estimator(), in_keys=["pixels"]),
        ResetToNovelState(memory, admit_delay=0),
    )
    return TransformedEnv(_minigrid(), transforms)


def _batched(kind, make, n=2):
    """``SerialEnv`` / ``ParallelEnv`` (forked) of ``n`` envs of ``make`` (one factory, or a list of them)."""
    if kind == "serial":
        return SerialEnv(n, make)
    return ParallelEnv(n, make, mp_start_method="fork")


def _close(env):
    env.close(raise_if_closed=False)


def _saved_and_loaded(state):
    """``state`` through ``torch.save`` and ``torch.load(weights_only=True)``, as a checkpoint goes."""
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def _upsampled(frames, k=3):
    """Integer upsampling by area is a nearest-neighbour repeat: every output cell lies in one input cell."""
    return frames.repeat_interleave(k, -2).repeat_interleave(k, -1)


def _scores(est, obs):
    """What NoveltyTransform writes for ``obs`` (``[*batch, C, H, W]``): the estimator's score, ``[*batch, 1]``."""
    return est.score(obs.reshape(-1, *est.observation_shape)).reshape(*obs.shape[: -len(est.observation_shape)], 1)


@pytest.fixture(scope="module")
def minigrid_rollout():
    """Six MiniGrid steps with no transform: a collected batch to score offline."""
    torch.manual_seed(0)
    return _minigrid().rollout(6).clone()


def _same(a, b):
    keys = set(a.keys(True, True))
    return keys == set(b.keys(True, True)) and all(torch.equal(a.get(k), b.get(k)) for k in keys)


# ====================================================================== NoveltyTransform
@pytest.mark.parametrize("kind", ["single", "trans_serial", "trans_parallel"])
def test_novelty_scores_the_reset_and_every_step_on_minigrid_pixels(kind):
    """A single env and the scoring placement the docstring recommends, over a batched env (one call
    for all workers, in the process that trains the estimator): reset and step are checked apart."""
    est = _pixel_estimator()
    base = _minigrid() if kind == "single" else _batched(kind.split("_")[1], functools.partial(_minigrid))
    env = TransformedEnv(base, NoveltyTransform(est, in_keys=["pixels"]))
    try:
        check_env_specs(env)
        reset = env.reset()
        torch.testing.assert_close(reset["novelty"], _scores(est, reset["pixels"]))
        td = env.rollout(4)
        assert td["next", "novelty"].shape == (*td.batch_size, 1) and td["next", "novelty"].dtype == torch.float32
        torch.testing.assert_close(td["next", "novelty"], _scores(est, td["next", "pixels"]))
        torch.testing.assert_close(td["novelty"], _scores(est, td["pixels"]))  # the reset state's, carried to the root
    finally:
        _close(env)


def test_novelty_scores_a_replay_buffer_sample_and_keeps_scores_it_finds(minigrid_rollout):
    """``extend`` runs ``inv`` (a pass-through: the storage holds the raw batch), ``sample`` runs ``forward``."""
    est = _pixel_estimator()
    rb = ReplayBuffer(storage=LazyTensorStorage(6), transform=NoveltyTransform(est, in_keys=["pixels"]), batch_size=4)
    rb.extend(minigrid_rollout.clone())
    assert ("next", "novelty") not in rb.storage[:].keys(True)
    sample = rb.sample()
    torch.testing.assert_close(sample["next", "novelty"], _scores(est, sample["next", "pixels"]))
    # a batch scored in the env already keeps its scores (as ClipPPOLoss keeps an advantage it finds)
    scored = minigrid_rollout.clone()
    scored["next", "novelty"] = torch.full((6, 1), -7.0)
    rb = ReplayBuffer(storage=LazyTensorStorage(6), transform=NoveltyTransform(est, in_keys=["pixels"]), batch_size=4)
    rb.extend(scored)
    assert (rb.sample()["next", "novelty"] == -7.0).all()


# ====================================================================== EpisodicNovelty
@pytest.mark.parametrize("kind", ["serial", "parallel"])
def test_episodic_over_a_batched_env_restarts_each_env_at_its_own_resets(kind):
    """TransformedEnv(Serial/ParallelEnv(...), EpisodicNovelty): episodes of 3 and 4 steps, so the batched
    env's partial resets (one env done, the other not) must reset one matrix only."""
    makers = [functools.partial(_minigrid, max_episode_steps=3), functools.partial(_minigrid, max_episode_steps=4)]
    env = TransformedEnv(_batched(kind, makers), EpisodicNovelty(_constant, in_keys=["pixels"], ridge=RIDGE))
    try:
        check_env_specs(env)
        td = env.rollout(8, break_when_any_done=False)
        # after k states of the running episode (the reset state included), b = 2 / (ridge + 2 k)
        first = torch.tensor([2 / (RIDGE + 2 * k) for k in (1, 2, 3)] * 3)[:8]
        second = torch.tensor([2 / (RIDGE + 2 * k) for k in (1, 2, 3, 4)] * 2)
        assert td["next", "done"].squeeze(-1).sum(-1).tolist() == [2, 2]
        torch.testing.assert_close(td["next", "episodic_novelty"].squeeze(-1), torch.stack([first, second]))
        torch.testing.assert_close(td["episodic_novelty"][:, 0].squeeze(-1), torch.full((2,), 2 / RIDGE))
    finally:
        _close(env)


def test_episodic_on_a_replay_buffer_of_whole_trajectories_matches_the_env():
    """A buffer whose items are whole ``[T]`` trajectories (sampled in order, ``[envs, T]``) gives the bonus
    the env gave: EpisodicNovelty.forward takes ``[*envs, T]`` batches."""
    makers = [functools.partial(_minigrid, max_episode_steps=4, seed=i) for i in range(2)]
    env = TransformedEnv(SerialEnv(2, makers), EpisodicNovelty(_Mean(), in_keys=["pixels"], out_keys=["in_env"]))
    td = env.rollout(7, break_when_any_done=False)
    rb = ReplayBuffer(
        storage=LazyTensorStorage(2),
        sampler=SamplerWithoutReplacement(shuffle=False),
        batch_size=2,
        transform=EpisodicNovelty(_Mean(), in_keys=["pixels"]),
    )
    rb.extend(td)
    sample = rb.sample()
    assert sample.batch_size == (2, 7) and int(sample["next", "done"].sum()) == 2
    torch.testing.assert_close(sample["next", "episodic_novelty"], sample["next", "in_env"], rtol=1e-4, atol=1e-6)


# ====================================================================== CombinedNovelty
def test_combined_novelty_on_a_replay_buffer_sample():
    g = torch.rand(8, 1) + 0.5
    e = torch.rand(8, 1) + 0.1
    batch = TensorDict({"next": {"novelty": g, "episodic_novelty": e}}, [8])
    rb = ReplayBuffer(
        storage=LazyTensorStorage(8),
        sampler=SamplerWithoutReplacement(),
        batch_size=8,
        transform=CombinedNovelty(),
    )
    rb.extend(batch)
    assert ("next", "combined_novelty") not in rb.storage[:].keys(True)
    sample = rb.sample()
    torch.testing.assert_close(
        sample["next", "combined_novelty"], sample["next", "novelty"] * sample["next", "episodic_novelty"]
    )
    total = CombinedNovelty(mode="sum")
    rb = ReplayBuffer(storage=LazyTensorStorage(8), sampler=SamplerWithoutReplacement(), batch_size=8, transform=total)
    rb.extend(batch)
    sample = rb.sample()
    torch.testing.assert_close(
        sample["next", "combined_novelty"],
        sample["next", "novelty"] / g.mean() + sample["next", "episodic_novelty"] / e.mean(),
    )
    assert int(total.count) == 8


def test_combined_novelty_in_an_env_works_or_refuses_by_name():
    """The contract: a mode that cannot work raises a clear error (StepCounter.forward does); else it works."""
    env = TransformedEnv(
        _minigrid(),
        Compose(
            NoveltyTransform(_pixel_estimator(), in_keys=["pixels"]),
            EpisodicNovelty(_Mean(), in_keys=["pixels"]),
            CombinedNovelty(),
        ),
    )
    try:
        check_env_specs(env)
        td = env.rollout(3)
    except Exception as err:  # any refusal will do, if it names the transform
        assert "CombinedNovelty" in str(err), f"unclear refusal: {type(err).__name__}: {str(err)[:200]}"
    else:
        torch.testing.assert_close(
            td["next", "combined_novelty"], td["next", "novelty"] * td["next", "episodic_novelty"]
        )


# ====================================================================== the batch pipeline, in a Compose
@pytest.mark.parametrize("norm", ["eq5", "rnd"])
def test_the_novelty_transforms_compose_on_a_collected_batch_before_a_model(norm):
    """Compose(NoveltyTransform, EpisodicNovelty, CombinedNovelty, a normaliser) as one module on a
    collected ``[envs, T]`` batch, read by a model after it (TorchRL's test_transform_model)."""
    est = _pixel_estimator()
    makers = [functools.partial(_minigrid, max_episode_steps=4, seed=i) for i in range(2)]
    env = TransformedEnv(SerialEnv(2, makers), EpisodicNovelty(est, in_keys=["pixels"], out_keys=["in_env"]))
    batch = env.rollout(6, break_when_any_done=False)
    normaliser = (
        IntrinsicRewardNorm(in_keys=["combined_novelty", "reward"])
        if norm == "eq5"
        else IntrinsicReturnNorm(in_keys=["combined_novelty"], gamma=0.9)
    )
    pipeline = Compose(
        NoveltyTransform(est, in_keys=["pixels"]),
        EpisodicNovelty(est, in_keys=["pixels"]),
        CombinedNovelty(),
        normaliser,
    )
    head = nn.Linear(1, 1)
    model = nn.Sequential(pipeline, TensorDictModule(head, in_keys=[("next", "intrinsic_reward")], out_keys=["value"]))
    out = model(batch)
    nxt = out["next"]
    torch.testing.assert_close(nxt["novelty"], _scores(est, nxt["pixels"]))
    torch.testing.assert_close(nxt["episodic_novelty"], nxt["in_env"], rtol=1e-4, atol=1e-6)
    combined = nxt["novelty"] * nxt["episodic_novelty"]
    torch.testing.assert_close(nxt["combined_novelty"], combined)
    b = combined.double()
    if norm == "eq5":
        want = (b - b.mean() + nxt["reward"].double().mean()) / b.std(unbiased=False)
    else:  # R_t = gamma R_{t-1} + B_t over time, per env; r_i = B / std(R)
        returns, state = torch.empty_like(b), torch.zeros(2, 1, dtype=torch.float64)
        for t in range(b.shape[1]):
            state = 0.9 * state + b[:, t]
            returns[:, t] = state
        want = b / returns.std(unbiased=False)
    torch.testing.assert_close(nxt["intrinsic_reward"].double(), want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["value"], head(nxt["intrinsic_reward"]))
    assert int(normaliser.count) == 12


# ====================================================================== the normalisers
_NORM_LAYOUTS = [
    pytest.param("rnd", "single", id="rnd-single"),
    pytest.param("rnd", "serial_trans", id="rnd-serial_trans"),
    pytest.param("rnd", "parallel_trans", id="rnd-parallel_trans"),
    pytest.param("rnd", "trans_serial", id="rnd-trans_serial"),
    pytest.param("rnd", "trans_parallel", id="rnd-trans_parallel"),
    pytest.param("eq5", "trans_serial", id="eq5-trans_serial"),  # eq5 single / serial_trans / parallel_trans:
    pytest.param("eq5", "trans_parallel", id="eq5-trans_parallel"),  # tests/envs/test_intrinsic.py
]


@pytest.mark.parametrize("kind, layout", _NORM_LAYOUTS)
def test_normaliser_env_layouts_write_with_the_current_stats_and_never_update_them(kind, layout):
    """In an env, ``_step`` writes r_i with the statistics it holds (fresh ones inside workers; ones
    folded in from a batch over a batched env) and does not update them: batches do."""
    in_workers = layout.endswith("_trans")
    if layout == "single":
        env = _mock_with_norm(kind)
    elif in_workers:
        env = _batched(layout.split("_")[0], functools.partial(_mock_with_norm, kind))
    else:
        norm = _norm(kind)
        warm = TensorDict(
            {"next": {"novelty": torch.rand(2, 5, 1) * 3 + 1, "reward": torch.rand(2, 5, 1)}}, [2, 5]
        )  # non-trivial statistics: mean about 2.5, std about 0.9
        norm(warm)
        env = TransformedEnv(
            _batched(layout.split("_")[1], functools.partial(_mock)),
            Compose(NoveltyTransform(_vector_estimator()), norm),
        )
    try:
        check_env_specs(env)
        td = env.rollout(4)
        if in_workers:  # each worker's fresh statistics: eq5 (B - 0 + 0) / 1, rnd B / 1
            torch.testing.assert_close(td["next", "intrinsic_reward"], td["next", "novelty"])
            return
        norm = env.transform[1]
        state = {k: v.clone() for k, v in norm.state_dict().items()}
        torch.testing.assert_close(td["next", "intrinsic_reward"], norm.normalize(td["next", "novelty"]))
        if layout != "single":
            assert not torch.allclose(td["next", "intrinsic_reward"], td["next", "novelty"])  # the warm statistics
        env.rollout(3)
        assert all(torch.equal(v, state[k]) for k, v in norm.state_dict().items())  # count, mean, var, filter
    finally:
        _close(env)


def test_reward_norm_updates_on_each_replay_buffer_sample_until_frozen():
    est = _vector_estimator()
    td = TransformedEnv(_mock(), NoveltyTransform(est)).rollout(8)
    norm = IntrinsicRewardNorm()
    rb = ReplayBuffer(storage=LazyTensorStorage(8), sampler=SamplerWithoutReplacement(), batch_size=8, transform=norm)
    rb.extend(td)
    assert ("next", "intrinsic_reward") not in rb.storage[:].keys(True)
    sample = rb.sample()
    b, r = sample["next", "novelty"].double(), sample["next", "reward"].double()
    torch.testing.assert_close(
        sample["next", "intrinsic_reward"].double(),
        (b - b.mean() + r.mean()) / b.std(unbiased=False),
        rtol=1e-5,
        atol=1e-6,
    )
    assert int(norm.count) == 8
    rb.sample()
    assert int(norm.count) == 16
    norm.freeze()
    state = {k: v.clone() for k, v in norm.state_dict().items()}
    sample = rb.sample()
    assert all(torch.equal(v, state[k]) for k, v in norm.state_dict().items())
    torch.testing.assert_close(sample["next", "intrinsic_reward"], norm.normalize(sample["next", "novelty"]))


def test_return_norm_walks_time_over_replay_buffer_trajectories_and_freezes():
    """A buffer of whole trajectories, sampled in order as ``[envs, T]``: the filter walks time per env;
    frozen, neither the filter nor the statistics move."""
    novelty = torch.rand(2, 5, 1)
    norm = IntrinsicReturnNorm(gamma=0.5)
    rb = ReplayBuffer(
        storage=LazyTensorStorage(2), sampler=SamplerWithoutReplacement(shuffle=False), batch_size=2, transform=norm
    )
    rb.extend(TensorDict({"next": {"novelty": novelty}}, [2, 5]))
    out = rb.sample()["next", "intrinsic_reward"]
    b = novelty.squeeze(-1).double()
    returns, state = torch.empty_like(b), torch.zeros(2, dtype=torch.float64)
    for t in range(5):
        state = 0.5 * state + b[:, t]
        returns[:, t] = state
    torch.testing.assert_close(norm.filter_state, returns[:, -1])
    torch.testing.assert_close(out.squeeze(-1).double(), b / returns.std(unbiased=False), rtol=1e-5, atol=1e-6)
    norm.freeze()
    state = {k: v.clone() for k, v in norm.state_dict().items()}
    again = rb.sample()["next", "intrinsic_reward"]
    assert all(torch.equal(v, state[k]) for k, v in norm.state_dict().items())
    torch.testing.assert_close(again, out)  # same statistics, same batch


@pytest.mark.parametrize("kind", ["eq5", "rnd"])
def test_normalisers_read_and_write_nested_keys(kind):
    est = _vector_estimator()
    nested_novelty, nested_reward = ("intrinsic", "novelty"), ("intrinsic", "reward")
    norm = (
        IntrinsicRewardNorm(in_keys=[nested_novelty, "reward"], out_keys=[nested_reward])
        if kind == "eq5"
        else IntrinsicReturnNorm(in_keys=[nested_novelty], out_keys=[nested_reward])
    )
    env = TransformedEnv(_mock(), Compose(NoveltyTransform(est, out_keys=[nested_novelty]), norm))
    check_env_specs(env)
    assert nested_reward in env.reward_keys and nested_reward in env.full_reward_spec.keys(True, True)
    td = env.rollout(4)
    torch.testing.assert_close(td["next", "intrinsic", "novelty"], _scores(est, td["next", "observation"]))
    batch = td.clone()
    del batch["next", "intrinsic", "reward"]
    norm(batch)
    assert batch["next", "intrinsic", "reward"].shape == (4, 1) and int(norm.count) == 4


# ====================================================================== inverse and input spec
def _inverse_cases():
    est = _pixel_estimator()
    return {
        "novelty": (_minigrid, lambda: NoveltyTransform(est, in_keys=["pixels"])),
        "episodic": (_minigrid, lambda: EpisodicNovelty(_Mean(), in_keys=["pixels"])),
        "area_resize": (_minigrid, lambda: AreaResize(84, in_keys=["pixels"])),
        "reward_norm": (
            _mock,
            lambda: Compose(NoveltyTransform(_vector_estimator()), IntrinsicRewardNorm()),
        ),
        "return_norm": (
            _mock,
            lambda: Compose(NoveltyTransform(_vector_estimator()), IntrinsicReturnNorm()),
        ),
    }


@pytest.mark.parametrize("name", ["novelty", "episodic", "area_resize", "reward_norm", "return_norm"])
def test_transforms_without_an_inverse_pass_data_through_and_leave_the_input_spec(name):
    make_base, make_transform = _inverse_cases()[name]
    base = make_base()
    env = TransformedEnv(make_base(), make_transform())
    assert env.full_action_spec == base.full_action_spec and env.full_state_spec == base.full_state_spec
    td = env.rollout(3)
    out = env.transform.inv(td.clone())
    assert _same(out, td)
    transform = make_transform()  # detached, on the base env's input spec
    assert transform.transform_input_spec(base.input_spec.clone()) == base.input_spec


def test_combined_novelty_has_no_inverse_and_leaves_the_input_spec():
    """Batch-only: checked on a batch and on an env's input spec, not in an env."""
    batch = TensorDict({"next": {"novelty": torch.rand(4, 1), "episodic_novelty": torch.rand(4, 1)}}, [4])
    t = CombinedNovelty(mode="sum")
    assert _same(t.inv(batch.clone()), batch) and int(t.count) == 0
    base = _minigrid()
    assert t.transform_input_spec(base.input_spec.clone()) == base.input_spec


# ====================================================================== state_dict round trips
def _norm_batch(seed):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "next": {
                "novelty": torch.rand(2, 5, 1, generator=g) * (seed + 1),
                "reward": torch.rand(2, 5, 1, generator=g),
            }
        },
        [2, 5],
    )


def _combined_batch(seed):
    g = torch.Generator().manual_seed(seed)
    nxt = {"novelty": torch.rand(6, 1, generator=g) * (seed + 1), "episodic_novelty": torch.rand(6, 1, generator=g)}
    return TensorDict({"next": nxt}, [6])


def _seeded(seed, transform_cls, **kwargs):
    """A transform over an estimator whose weights come from ``seed``."""
    torch.manual_seed(seed)
    return transform_cls(_pixel_estimator(), **kwargs)


_STATE_CASES = {
    # make(seed), a batch maker, the out key, whether a first batch builds running state before saving
    "novelty": (
        lambda s: _seeded(s, NoveltyTransform, in_keys=["pixels"]),
        None,
        ("next", "novelty"),
        False,
    ),
    "episodic": (
        lambda s: _seeded(s, EpisodicNovelty, in_keys=["pixels"]),
        None,
        ("next", "episodic_novelty"),
        False,
    ),
    "combined_sum": (lambda s: CombinedNovelty(mode="sum"), _combined_batch, ("next", "combined_novelty"), True),
    "reward_norm": (lambda s: IntrinsicRewardNorm(), _norm_batch, ("next", "intrinsic_reward"), True),
    "return_norm": (lambda s: IntrinsicReturnNorm(gamma=0.9), _norm_batch, ("next", "intrinsic_reward"), True),
}


@pytest.mark.parametrize("name", list(_STATE_CASES))
def test_state_dict_round_trip_carries_what_the_transform_computes_with(name, minigrid_rollout):
    """Through torch.save / torch.load(weights_only=True): the loaded transform gives the original's output on
    the next batch; a fresh one (other weights, or no statistics) does not."""
    make, batch_of, out_key, stateful = _STATE_CASES[name]
    original = make(0)
    if stateful:
        original(batch_of(0))  # the running statistics (and RND's filter) of one batch
        nxt = batch_of(1)
    else:
        nxt = minigrid_rollout
    state = original.state_dict()
    assert state, f"{name}: nothing in the state_dict"
    loaded, fresh = make(1), make(1)
    loaded.load_state_dict(_saved_and_loaded(state))
    assert all(torch.equal(v, state[k]) for k, v in loaded.state_dict().items())
    want = original(nxt.clone())[out_key]
    torch.testing.assert_close(loaded(nxt.clone())[out_key], want)
    assert not torch.allclose(fresh(nxt.clone())[out_key], want)


# ====================================================================== EnvSnapshot
def test_env_snapshot_on_minigrid_restores_a_state_by_hand_as_its_docstring_shows():
    env = _minigrid_snapshot()
    check_env_specs(env)
    capacity = env.transform.capacity
    spec = env.observation_spec["env_state"]
    assert spec.shape == (capacity,) and spec.dtype == torch.uint8
    assert env.full_state_spec["restore_state"].shape == (capacity,) and env.full_state_spec["restore"].shape == (1,)
    start = env.reset()
    assert start["env_state"].any() and not start["restore"].any()  # a state, and no request
    td = env.rollout(8, break_when_any_done=False)
    moved = [t for t in range(5) if not torch.equal(td["next", "pixels"][t], start["pixels"])]
    assert moved, "the random actions never changed the view: pick another seed"
    k = moved[0]
    request = env.reset()
    request.update({"restore_state": td["next", "env_state"][k], "restore": torch.ones(1, dtype=torch.bool)})
    back = env.reset(request)
    assert torch.equal(back["pixels"], td["next", "pixels"][k]) and torch.equal(
        back["agent_cell"], td["next", "agent_cell"][k]
    )
    # the same actions from the restored state replay the same frames
    for t in range(k + 1, 8):
        back["action"] = td["action"][t]
        back = env.step(back)["next"]
        assert torch.equal(back["pixels"], td["next", "pixels"][t])


@pytest.mark.parametrize("kind", ["serial", "parallel"])
def test_env_snapshot_sub_envs_pass_check_env_specs(kind):
    """TorchRL's serial_trans / parallel_trans case: Serial/ParallelEnv(2, lambda: TransformedEnv(env, t)). The
    batched env passes on a sub-env's observation keys only: the empty restore request is an observation too."""
    env = _batched(kind, functools.partial(_minigrid_snapshot))
    try:
        check_env_specs(env)
        td = env.rollout(3, break_when_any_done=False)
        assert not td["next", "restore"].any() and not td["next", "restore_state"].any()
    finally:
        _close(env)


@pytest.mark.parametrize("kind", ["serial", "parallel"])
def test_env_snapshot_in_batched_sub_envs_restores_only_the_env_asked(kind):
    """Serial/ParallelEnv(2, lambda: TransformedEnv(MiniGrid, EnvSnapshot())): a state of env 0 restored into
    env 1 by a partial reset, through the batched env's state buffers; env 0 runs on."""
    env = _batched(kind, [functools.partial(_minigrid_snapshot, seed=i) for i in range(2)])
    try:
        td = env.rollout(4, break_when_any_done=False)
        assert td["next", "env_state"].shape == (2, 4, env.observation_spec["env_state"].shape[-1])
        # a state of env 0 that env 1's own reset would not give
        moved = [t for t in range(4) if not torch.equal(td["next", "pixels"][0, t], td["pixels"][1, 0])]
        assert moved, "env 0's view never changed: pick other seeds"
        k = moved[0]
        state0, pixels0 = td["next", "env_state"][0, k], td["next", "pixels"][0, k]
        capacity = state0.numel()
        request = td[:, -1]["next"].clone()  # where the envs are: env 0 keeps it (TorchRL's partial reset)
        request["_reset"] = torch.tensor([[False], [True]])
        request["restore"] = torch.tensor([[False], [True]])
        request["restore_state"] = torch.stack([torch.zeros(capacity, dtype=torch.uint8), state0])
        out = env.reset(request)
        assert torch.equal(out["pixels"][0], td["next", "pixels"][0, -1])  # not reset
        assert torch.equal(out["pixels"][1], pixels0)  # env 0's state, in env 1
        assert torch.equal(out["agent_cell"][1], td["next", "agent_cell"][0, k])
    finally:
        _close(env)


@pytest.mark.parametrize("kind", ["serial", "parallel"])
def test_env_snapshot_over_a_batched_env_refuses_naming_the_sub_env_fix(kind):
    env = TransformedEnv(_batched(kind, functools.partial(_minigrid)), EnvSnapshot())
    try:
        with pytest.raises(SnapshotError, match=r"EnvSnapshot\(\) on each sub-env"):
            env.observation_spec
    finally:
        _close(env)


def test_env_snapshot_on_a_replay_buffer_sample_refuses_by_name():
    env = _minigrid_snapshot()
    td = env.rollout(4)
    rb = ReplayBuffer(storage=LazyTensorStorage(4), transform=EnvSnapshot(), batch_size=2)
    rb.extend(td)
    with pytest.raises(NotImplementedError, match="EnvSnapshot"):
        rb.sample()


def test_env_snapshot_and_reset_to_novel_state_have_no_inverse_and_own_the_restore_keys():
    """EnvSnapshot adds exactly the two state keys of a restore request; ResetToNovelState consumes them (and
    ``env_state``), so the full stack's input spec is the base env's. Neither inverts: ``inv`` passes data
    through. EnvSnapshot keeps no tensors (the states travel in the tensordict)."""
    base = _minigrid()
    snap = _minigrid_snapshot()
    assert set(snap.full_state_spec.keys()) - set(base.full_state_spec.keys()) == {"restore_state", "restore"}
    assert snap.full_action_spec == base.full_action_spec
    td = snap.rollout(3)
    assert _same(snap.transform.inv(td.clone()), td)
    assert snap.transform.state_dict() == {}
    full = _resettable_minigrid()
    assert full.full_state_spec == base.full_state_spec and full.full_action_spec == base.full_action_spec
    assert "env_state" not in full.observation_spec.keys()
    td = full.rollout(3)
    assert _same(full.transform.inv(td.clone()), td)


# ====================================================================== ResetToNovelState
@pytest.mark.parametrize("kind", ["serial", "parallel"])
def test_reset_to_novel_state_inside_batched_sub_envs(kind):
    """Serial/ParallelEnv(2, lambda: TransformedEnv(MiniGrid, Compose(EnvSnapshot, NoveltyTransform,
    ResetToNovelState))): each worker keeps its own memory and restores from it after an epoch."""
    env = _batched(kind, functools.partial(_resettable_minigrid))
    try:
        check_env_specs(env)
        first = env.reset()
        td = env.rollout(8, break_when_any_done=False, auto_reset=False, tensordict=first)
        assert "env_state" not in td.keys(True) and ("next", "env_state") not in td.keys(True)  # not stored
        assert td["next", "memory_novelty"].shape == (2, 8, 3)
        out = env.reset()
        assert out["reset_from_memory"].all()  # both workers rotated an epoch of 6 steps
        lo, mean, hi = out["memory_novelty"].unbind(-1)
        assert (lo <= mean).all() and (mean <= hi).all() and (hi > 0).all()
    finally:
        _close(env)


def test_reset_to_novel_state_has_no_forward_on_a_replay_buffer_sample():
    """An env-only transform: TorchRL's default refuses a replay-buffer batch, naming it."""
    env = TransformedEnv(_minigrid(), Compose(EnvSnapshot(), NoveltyTransform(_pixel_estimator(), in_keys=["pixels"])))
    td = env.rollout(4)
    rb = ReplayBuffer(storage=LazyTensorStorage(4), transform=ResetToNovelState(NoveltyMemory(2)), batch_size=2)
    rb.extend(td)  # inv: a pass-through
    assert _same(rb.storage[:], td)
    with pytest.raises(NotImplementedError, match="ResetToNovelState"):
        rb.sample()


def test_reset_to_novel_state_resumes_from_a_saved_memory():
    """The memory is its running state, checkpointed by NoveltyMemory.state_dict (uint8 tensors, so it loads with
    weights_only=True): a fresh env over the loaded memory starts its first episode from a saved state."""
    env = _resettable_minigrid()
    memory = env.transform[-1].memory
    env.rollout(6, break_when_any_done=False)
    assert memory.previous_size == 3
    kept = [restore(_minigrid(), decode_state(s))["pixels"] for _, s in memory.previous_items()]
    saved = _saved_and_loaded(memory.state_dict())
    resumed = _resettable_minigrid()
    assert not resumed.reset()["reset_from_memory"].any()  # before loading: a plain first epoch
    resumed.transform[-1].memory.load_state_dict(saved)
    assert [b for b, _ in resumed.transform[-1].memory.previous_items()] == [b for b, _ in memory.previous_items()]
    td = resumed.reset()
    assert td["reset_from_memory"].all() and any(torch.equal(td["pixels"], k) for k in kept)
    torch.testing.assert_close(td["memory_novelty"], torch.tensor(memory.stats(), dtype=torch.float32))


# ====================================================================== AreaResize
@pytest.mark.parametrize("kind", ["single", "serial_trans", "parallel_trans", "trans_serial", "trans_parallel"])
def test_area_resize_on_minigrid_frames_in_every_env_layout(kind):
    """AreaResize(84) on MiniGrid's 28 x 28 uint8 frames, to a nested key: a x3 nearest-neighbour repeat of
    both the reset and the step frames, alone, in sub-envs and over a batched env."""
    out_key = ("resized", "pixels")
    if kind == "single":
        env = _minigrid_resized(out_key)
    elif kind.endswith("_trans"):
        env = _batched(kind.split("_")[0], functools.partial(_minigrid_resized, out_key))
    else:
        env = TransformedEnv(
            _batched(kind.split("_")[1], functools.partial(_minigrid)),
            AreaResize(84, in_keys=["pixels"], out_keys=[out_key]),
        )
    try:
        check_env_specs(env)
        spec = env.observation_spec[out_key]
        assert spec.shape[-3:] == (3, 84, 84) and spec.dtype == torch.uint8
        td = env.rollout(3)
        assert torch.equal(td[out_key], _upsampled(td["pixels"]))
        assert torch.equal(td["next", "resized", "pixels"], _upsampled(td["next", "pixels"]))
    finally:
        _close(env)


def test_area_resize_overwrites_pixels_and_keeps_a_uint8_spec():
    env = TransformedEnv(_minigrid(), AreaResize(84, in_keys=["pixels"]))
    check_env_specs(env)
    spec = env.observation_spec["pixels"]
    assert spec.shape == (3, 84, 84) and spec.dtype == torch.uint8
    td = env.rollout(3)
    assert td["pixels"].shape == (3, 3, 84, 84) and td["next", "pixels"].dtype == torch.uint8


def test_area_resize_on_a_replay_buffer_sample_averages_2x2_blocks(minigrid_rollout):
    rb = ReplayBuffer(
        storage=LazyTensorStorage(6),
        sampler=SamplerWithoutReplacement(shuffle=False),
        batch_size=6,
        transform=AreaResize(14, in_keys=["pixels", ("next", "pixels")]),
    )
    rb.extend(minigrid_rollout.clone())
    assert rb.storage[:]["pixels"].shape[-2:] == (28, 28)  # inv: a pass-through, the storage keeps the frames
    sample = rb.sample()
    for key in ("pixels", ("next", "pixels")):
        frames = minigrid_rollout[key]
        want = (F.avg_pool2d(frames.float(), 2) + 0.5).to(torch.uint8)  # area average, rounded
        assert sample[key].dtype == torch.uint8 and torch.equal(sample[key], want)
    assert torch.equal(sample["agent_cell"], minigrid_rollout["agent_cell"])  # other keys untouched


def test_area_resize_composes_with_the_novelty_transform_offline_as_in_the_env():
    """Compose(AreaResize, NoveltyTransform) before a model, on root keys of a batch (no ``"next"``), scores
    what the same Compose scored in the env."""
    est = _pixel_estimator((3, 84, 84))
    env = TransformedEnv(
        _minigrid(),
        Compose(AreaResize(84, in_keys=["pixels"], out_keys=["big"]), NoveltyTransform(est, in_keys=["big"])),
    )
    td = env.rollout(4)
    offline = Compose(
        AreaResize(84, in_keys=["pixels"], out_keys=["big"]),
        NoveltyTransform(est, in_keys=["big"], out_keys=["offline"]),
    )
    head = nn.Linear(1, 1)
    model = nn.Sequential(offline, TensorDictModule(head, in_keys=["offline"], out_keys=["value"]))
    out = model(td.select("pixels").clone())
    assert out["big"].shape == (4, 3, 84, 84)
    torch.testing.assert_close(out["offline"], td["novelty"])
    torch.testing.assert_close(out["value"], head(td["novelty"]))
