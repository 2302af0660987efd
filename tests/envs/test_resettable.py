"""Issue 5: novelty memory, snapshots and reset-to-novel-state."""

import random
from pathlib import Path

import pytest
import torch
from torchrl.envs import Compose, GymEnv, RewardSum, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_adventurer.envs import EnvSnapshot, NoveltyTransform
from torchrl_adventurer.envs.factory import make_env, make_single_env
from torchrl_adventurer.envs.memory import NoveltyMemory, ResetToNovelState
from torchrl_adventurer.envs.snapshot import SnapshotError, decode_state, restore, snapshot
from torchrl_adventurer.novelty import make_estimator

ROOT = Path(__file__).resolve().parents[2]


def _play(env, td, actions, key):
    obs, rewards = [], []
    for a in actions:
        td.set("action", torch.as_tensor(a))
        out = env.step(td)
        obs.append(out["next", key].clone())
        rewards.append(float(out["next", "reward"]))
        assert not out["next", "done"].any(), "pick a shorter replay"
        td = step_mdp(out)
    return obs, rewards


@pytest.mark.parametrize("name, key", [("montezuma", "pixels"), ("fetch_pick_and_place", "observation")])
def test_restore_then_replay_is_exactly_deterministic(name, key):
    env = make_single_env(name, seed=3)
    rng = random.Random(0)
    sample = (
        (lambda: rng.randrange(env.action_spec.space.n))
        if name == "montezuma"
        else (lambda: [rng.uniform(-1, 1) for _ in range(4)])
    )
    td = env.reset()
    warmup = [sample() for _ in range(15)]
    _, _ = _play(env, td, warmup, key)
    td = env.reset()
    _play(env, td, warmup, key)  # any state: the end of a warm-up
    state = snapshot(env)
    here = restore(env, state)  # the observation at the snapshot
    actions = [sample() for _ in range(25)]
    td0 = restore(env, state)
    first_obs, first_rew = _play(env, td0.clone(), actions, key)
    # play on elsewhere, then restore and replay the same actions
    _play(env, td0.clone(), [sample() for _ in range(5)], key)
    td1 = restore(env, state)
    assert torch.equal(td1[key], td0[key])
    again_obs, again_rew = _play(env, td1, actions, key)
    assert first_rew == again_rew
    assert all(torch.equal(a, b) for a, b in zip(first_obs, again_obs))
    assert torch.equal(here[key], td0[key])


def _plain_gym(env_id):
    import gymnasium as gym

    if env_id.startswith("ALE/"):
        import ale_py

        gym.register_envs(ale_py)
    else:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    return GymEnv(env_id)


@pytest.mark.parametrize(
    "make, key",
    [
        (lambda: make_single_env("fetch_pick_and_place", seed=3), "observation"),
        (lambda: make_single_env("hand_manipulate_block", seed=3), "observation"),
        (lambda: make_single_env("montezuma", seed=3), "pixels"),
        (lambda: _plain_gym("FetchPickAndPlace-v4"), "observation"),
        (lambda: _plain_gym("ALE/MontezumaRevenge-v5"), "pixels"),
    ],
    ids=["fetch_factory", "hand_factory", "montezuma_factory", "fetch_gymenv", "montezuma_gymenv"],
)
def test_a_restored_env_is_where_the_live_one_was_and_steps_as_it_did(make, key):
    """The live trajectory from a state and the one replayed from restore(env, snapshot(env)) of that state
    agree exactly, the observation at the snapshot included. MuJoCo's derived quantities (body and site poses
    as the last step left them) are part of the snapshot: without them Fetch's replay was off by 5e-4."""
    env = make()
    torch.manual_seed(0)
    warmup = [env.action_spec.rand() for _ in range(12)]
    actions = [env.action_spec.rand() for _ in range(25)]
    td = env.reset()
    for a in warmup:
        td = step_mdp(env.step(td.set("action", a)))
    state, here = snapshot(env), td[key].clone()
    live, live_rewards = _play(env, td, actions, key)
    back = restore(env, state)
    assert torch.equal(back[key], here)
    replay, replay_rewards = _play(env, back, actions, key)
    assert replay_rewards == live_rewards
    for t, (a, b) in enumerate(zip(live, replay)):
        assert torch.equal(a, b), f"step {t}: off by {float((a.double() - b.double()).abs().max()):.3g}"
    env.close()


def test_snapshot_refused_by_another_env_and_unsupported_envs_fail_early():
    mz, grav = make_single_env("montezuma"), make_single_env("gravitar")
    mz.reset(), grav.reset()
    with pytest.raises(ValueError, match="cannot be restored into"):
        restore(grav, snapshot(mz))
    fetch, hand = make_single_env("fetch_pick_and_place"), make_single_env("hand_manipulate_block")
    fetch.reset(), hand.reset()
    with pytest.raises(ValueError, match="cannot be restored into"):
        restore(hand, snapshot(fetch))
    plain = GymEnv("Pendulum-v1")
    with pytest.raises(SnapshotError, match="cannot snapshot"):
        snapshot(plain)
    with pytest.raises(SnapshotError, match="cannot snapshot"):
        TransformedEnv(plain, EnvSnapshot()).observation_spec
    est = make_estimator("bigan", (3,), hidden=16, latent_dim=4)
    with pytest.raises(SnapshotError, match="put EnvSnapshot\\(\\) first"):
        TransformedEnv(
            GymEnv("Pendulum-v1"), Compose(NoveltyTransform(est), ResetToNovelState(NoveltyMemory(4)))
        ).observation_spec
    with pytest.raises(ValueError, match="EnvSnapshot must come first"):
        TransformedEnv(make_single_env("fetch_pick_and_place"), Compose(RewardSum(), EnvSnapshot())).observation_spec


def test_memory_keeps_the_true_top_k_and_rotates():
    rng = random.Random(1)
    mem = NoveltyMemory(10, epoch_length=100)
    stream = [(rng.random(), i) for i in range(100)]
    for b, s in stream:
        mem.add(b, s)
        mem.tick()
    top = sorted(stream, reverse=True)[:10]
    assert mem.previous_items() == top and len(mem) == 0 and mem.epochs == 1
    assert {mem.sample()[0] for _ in range(200)} <= {s for _, s in top}
    lo, mean, hi = mem.stats()
    assert lo == top[-1][0] and hi == top[0][0]
    weighted = NoveltyMemory(2, weighting="novelty", seed=0)
    weighted.add(0.0, "dull"), weighted.add(10.0, "novel")
    weighted.rotate()
    draws = [weighted.sample()[0] for _ in range(200)]
    assert draws.count("novel") > 190
    with pytest.raises(IndexError, match="empty"):
        NoveltyMemory(3).sample()


def test_a_uniformly_ranked_memory_keeps_a_uniform_draw_of_what_it_was_offered():
    """ranking="uniform" (the control for the estimator's ranking): each offered state gets a draw from the
    memory's own RNG, so the K kept are a uniform sample of the epoch's states, not its K most novel."""
    stream = [(i / 1000, i) for i in range(1000)]  # novelty rises with the index: the top 10 are 990-999
    kept = []
    for seed in range(20):
        mem = NoveltyMemory(10, ranking="uniform", seed=seed)
        for b, i in stream:
            mem.add(mem.priority(b), i)
        mem.rotate()
        kept += [i for _, i in mem.previous_items()]
        assert all(0.0 <= v < 1.0 for v, _ in mem.previous_items())  # the values kept are the draws
    assert len(set(kept)) > 150 and 400 < sum(kept) / len(kept) < 600  # 200 draws of 0-999: mean 499.5, sd 20
    again, rng = NoveltyMemory(10, ranking="uniform", seed=0), random.Random(0)
    assert [again.priority(0.5) for _ in range(3)] == [rng.random() for _ in range(3)]  # its own seeded RNG
    assert NoveltyMemory(10).priority(0.25) == 0.25  # Appendix A: the novelty itself
    with pytest.raises(ValueError, match="ranking must be 'novelty' or 'uniform', got 'top'"):
        NoveltyMemory(10, ranking="top")
    with pytest.raises(ValueError, match="ranking='uniform' keeps random draws: set weighting='uniform'"):
        NoveltyMemory(10, ranking="uniform", weighting="novelty")


def _resettable_fetch(ranking: str = "novelty", **kwargs) -> tuple[TransformedEnv, NoveltyMemory]:
    """Fetch with a small BiGAN and a 5-state memory whose epoch is 60 steps."""
    env = make_single_env("fetch_pick_and_place", seed=0)
    est = make_estimator("bigan", tuple(env.observation_spec["observation"].shape), hidden=16, latent_dim=4)
    mem = NoveltyMemory(5, ranking=ranking, epoch_length=60, seed=0)
    return TransformedEnv(env, Compose(EnvSnapshot(), NoveltyTransform(est), ResetToNovelState(mem, **kwargs))), mem


def _kept_observations(mem: NoveltyMemory) -> list[torch.Tensor]:
    """The observations of the states the memory kept last epoch."""
    return [
        restore(make_single_env("fetch_pick_and_place"), decode_state(s))["observation"]
        for _, s in mem.previous_items()
    ]


@pytest.mark.parametrize("ranking", ["novelty", "uniform"])
def test_from_epoch_one_resets_start_from_memory_states(ranking):
    env, mem = _resettable_fetch(ranking)
    check_env_specs(env)  # (its rollout also feeds the memory)
    mem.rotate(), mem.rotate()  # start clean: first epoch
    epoch0 = env.rollout(60, break_when_any_done=False)
    assert not epoch0["reset_from_memory"].any()  # plain resets in the first epoch
    assert "env_state" not in epoch0.keys(True) and ("next", "env_state") not in epoch0.keys(True)  # not stored
    assert mem.previous_size == 5  # rotated after 60 steps
    kept_obs = _kept_observations(mem)
    kept_values = [v for v, _ in mem.previous_items()]
    for _ in range(3):
        td = env.reset()
        assert td["reset_from_memory"].all()
        assert any(torch.equal(td["observation"], o) for o in kept_obs)
        # the novelty written at a restore: the stored one (Appendix A), or the estimator's score of the restored
        # state when the memory kept random draws
        assert (float(td["novelty"]) in kept_values) == (ranking == "novelty")


@pytest.mark.parametrize("probability", [0.0, 0.5])
def test_below_probability_one_the_other_resets_start_where_the_env_starts(probability):
    """``probability`` (the recipe's ``memory_probability``): that share of resets
    restores a memory state, the others are the env's own resets."""
    env, mem = _resettable_fetch(probability=probability)
    env.rollout(60, break_when_any_done=False)
    assert mem.previous_size == 5
    kept_obs = _kept_observations(mem)
    flags = []
    for _ in range(120):
        td = env.reset()
        flags.append(bool(td["reset_from_memory"]))
        assert flags[-1] == any(torch.equal(td["observation"], o) for o in kept_obs)  # the flag says where it started
    assert (
        0.35 * 120 <= sum(flags) <= 0.65 * 120 if probability else not any(flags)
    )  # Binomial(120, 0.5): 4.4 sigma apart
    with pytest.raises(ValueError, match=r"probability must lie in \[0, 1\] or be an AdaptiveResetShare, got 1.5"):
        ResetToNovelState(mem, probability=1.5)


def test_admit_from_memory_keeps_the_episodes_from_the_envs_start_out_of_a_filled_memory():
    env, mem = _resettable_fetch(probability=0.0, admit_from="memory")
    env.rollout(60, break_when_any_done=False)  # the first epoch: the memory is empty, so every episode offers
    assert mem.previous_size == 5
    env.rollout(60, break_when_any_done=False)  # every reset where the env starts (probability 0): none offers
    assert mem.previous_size == 0
    env.rollout(60, break_when_any_done=False)  # the memory empty again: they offer
    assert mem.previous_size == 5
    plain, plain_mem = _resettable_fetch(probability=0.0)  # admit_from="all": every epoch
    plain.rollout(60, break_when_any_done=False), plain.rollout(60, break_when_any_done=False)
    assert plain_mem.previous_size == 5

    kept = {}
    for admit_from in ("all", "memory"):  # every episode from the memory: the two are one
        torch.manual_seed(0)
        env, mem = _resettable_fetch(probability=1.0, admit_from=admit_from)
        for _ in range(3):
            env.rollout(60, break_when_any_done=False)
        kept[admit_from] = [(b, s.tolist()) for b, s in mem.previous_items()]
    assert kept["all"] == kept["memory"] and len(kept["all"]) == 5
    with pytest.raises(ValueError, match="admit_from must be one of all, memory, got 'start'"):
        ResetToNovelState(mem, admit_from="start")


def test_serial_env_scores_in_one_batch_and_restores_only_the_envs_being_reset():
    env = make_env("fetch_pick_and_place", num_envs=2, seed=0, snapshots=True)
    est = make_estimator("bigan", tuple(env.observation_spec["observation"].shape[-1:]), hidden=16, latent_dim=4)
    calls = []
    est.register_forward_pre_hook(lambda *_: calls.append(1))
    mem = NoveltyMemory(4, epoch_length=2 * 30, seed=0)
    env.append_transform(Compose(NoveltyTransform(est), ResetToNovelState(mem)))
    check_env_specs(env)
    mem.rotate(), mem.rotate()  # start clean: first epoch
    calls.clear()
    first = env.rollout(30, break_when_any_done=False)
    assert len(calls) <= 31  # one scoring call per step for both envs (plus the reset)
    assert not first["next", "reset_from_memory"].any() and mem.previous_size == 4
    kept = [
        restore(make_single_env("fetch_pick_and_place"), decode_state(s))["observation"]
        for _, s in mem.previous_items()
    ]

    td = env.reset()
    assert td["reset_from_memory"].all()
    for i in range(2):
        assert any(torch.equal(td["observation"][i], o) for o in kept)
    # a partial reset restores env 1 only; env 0 keeps its state and flag
    td = env.rand_step(td)
    state0 = td["next", "observation"][0].clone()
    partial = td["next"].clone()
    partial["_reset"] = torch.tensor([[False], [True]])
    only = mem.previous_items()[0]
    mem.rotate(), mem.add(*only), mem.rotate()  # the only state env 1 can get
    out = env.reset(partial)
    torch.testing.assert_close(out["observation"][0], state0)
    torch.testing.assert_close(out["observation"][1], kept[0])
    torch.testing.assert_close(out["novelty"][1, 0], torch.tensor(only[0]))
    assert out["reset_from_memory"].all()
    env.close()


@pytest.mark.parametrize("name", ["fetch_pick_and_place", "montezuma"])
def test_restore_as_new_episode_restarts_the_step_cap(name):
    from torchrl_adventurer.envs.atari import make_atari_gym
    from torchrl_adventurer.envs.robotics import make_robotics_gym

    env = make_robotics_gym(name, seed=0) if name != "montezuma" else make_atari_gym(name, max_episode_steps=50, seed=0)
    env.reset(seed=0)
    for _ in range(45):
        env.step(env.action_space.sample())
    state = snapshot(env)

    def steps_to_truncation():
        for n in range(1, 200):
            *_, terminated, truncated, _ = env.step(env.action_space.sample())
            assert not terminated
            if truncated:
                return n

    restore(env, state)
    assert steps_to_truncation() == 5  # exact replay: the stored count
    restore(env, state, new_episode=True)
    assert steps_to_truncation() == 50  # a full episode from the restored state


def _fetch_with_snapshots():
    return TransformedEnv(make_single_env("fetch_pick_and_place"), EnvSnapshot())


def _restores_through_the_transforms_before_it(env, make_raw, key, transform):
    """Fill a memory, then check that restored resets show the stored states
    as the transforms between EnvSnapshot and ResetToNovelState make them."""
    mem = NoveltyMemory(3, epoch_length=int(env.batch_size.numel()) * 20, seed=0)
    est = make_estimator("rnd", tuple(env.observation_spec[key].shape[-1:]), hidden=8, latent_dim=4)
    env.append_transform(Compose(NoveltyTransform(est, in_keys=[key]), ResetToNovelState(mem, admit_delay=2)))
    check_env_specs(env)
    mem.rotate(), mem.rotate()
    env.rollout(20, break_when_any_done=False)
    assert mem.previous_size == 3
    kept = [transform(restore(make_raw(), decode_state(s))[key]) for _, s in mem.previous_items()]
    td = env.reset()
    assert td["reset_from_memory"].all()
    for obs in td[key].reshape(-1, td[key].shape[-1]):
        assert any(torch.allclose(obs, k) for k in kept)


def test_reset_to_novel_state_on_a_parallel_env_reapplies_the_transforms_before_it():
    from torchrl.envs import ObservationNorm, ParallelEnv

    norm = dict(loc=torch.tensor(1.0), scale=torch.tensor(2.0), in_keys=["observation"])
    env = TransformedEnv(ParallelEnv(2, _fetch_with_snapshots), ObservationNorm(**norm))
    try:
        _restores_through_the_transforms_before_it(
            env, lambda: make_single_env("fetch_pick_and_place"), "observation", lambda o: o * 2.0 + 1.0
        )  # ObservationNorm: obs * scale + loc
    finally:
        env.close()


def test_reset_to_novel_state_on_a_plain_ale_gym_env_with_torchrl_frame_transforms():
    from torchrl.envs import ToTensorImage

    def plain():
        return GymEnv("ALE/MontezumaRevenge-v5")

    env = TransformedEnv(plain(), Compose(EnvSnapshot(), ToTensorImage(in_keys=["pixels"])))
    snap = snapshot(env)  # the functions work on a plain GymEnv too
    assert torch.equal(restore(env, snap)["pixels"], torch.as_tensor(snap["inner"]["screen"]))

    def flat(o):  # what ToTensorImage makes of a raw screen
        return o.permute(2, 0, 1).float().div(255).reshape(-1)

    mem = NoveltyMemory(3, epoch_length=20, seed=0)
    est = make_estimator("rnd", (3, 210, 160), hidden=8, latent_dim=4, channels=(8, 8, 8))
    env.append_transform(Compose(NoveltyTransform(est, in_keys=["pixels"]), ResetToNovelState(mem, admit_delay=2)))
    check_env_specs(env)
    mem.rotate(), mem.rotate()
    env.rollout(20, break_when_any_done=False)
    kept = [flat(restore(plain(), decode_state(s))["pixels"]) for _, s in mem.previous_items()]
    td = env.reset()
    assert td["reset_from_memory"].all() and td["pixels"].dtype == torch.float32 and td["pixels"].max() <= 1.0
    assert any(torch.equal(td["pixels"].reshape(-1), k) for k in kept)


def _declared_requirements() -> dict:
    """pyproject.toml's requirements (dependencies and every extra), by normalised name."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10: pytest's own dependency
        import tomli as tomllib
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values() for r in extra)]
    out: dict = {}
    for line in declared:
        req = Requirement(line)
        out.setdefault(canonicalize_name(req.name), []).append(req)
    return out


def test_private_reaches_are_pinned_to_the_versions_they_were_written_for():
    """_compat.py is the one adapter over TorchRL's and gymnasium's internals
    (GymWrapper._env, TimeLimit._elapsed_steps, MujocoRobotEnv._get_obs, the Ray
    weight-sync timeout), written for the minor versions of WRITTEN_FOR. The
    installed versions must lie in the ranges pyproject.toml allows, and those
    ranges must stop before the next minor version, so that no fresh resolve
    installs a version the reaches were not checked against: when a library
    moves, re-check the reaches, then bump WRITTEN_FOR and the bound together."""
    import importlib.metadata as md

    from packaging.version import Version

    from torchrl_adventurer._compat import WRITTEN_FOR

    dist = {
        "torchrl": "torchrl",
        "gymnasium": "gymnasium",
        "ale_py": "ale-py",
        "gymnasium_robotics": "gymnasium-robotics",
        "minigrid": "minigrid",
    }
    assert set(WRITTEN_FOR) == set(dist)
    declared = _declared_requirements()
    for name, written in WRITTEN_FOR.items():
        major, minor = (int(v) for v in written.split("."))
        installed = Version(md.version(dist[name]))
        reqs = declared.get(dist[name])
        assert reqs, f"{dist[name]} is in WRITTEN_FOR but pyproject.toml does not declare it"
        for req in reqs:  # the core dependency, and each extra that names it
            assert req.specifier.contains(installed, prereleases=True), (
                f"{dist[name]} {installed} is installed, outside pyproject.toml's {req}"
            )
            beyond = [f"{major}.{minor + 1}.0", f"{major}.{minor + 1}.99", f"{major + 1}.0.0", "999.0"]
            allowed = [v for v in beyond if req.specifier.contains(v, prereleases=True)]
            assert not allowed, (
                f"pyproject.toml's {req} allows {allowed[0]}, beyond the {written}.x that _compat.WRITTEN_FOR "
                f"covers: give it an upper bound of <{major}.{minor + 1}, or re-check the reaches and bump both"
            )
    env = make_single_env("fetch_pick_and_place")
    env.reset()
    import gymnasium as gym

    from torchrl_adventurer._compat import elapsed_steps, robot_obs
    from torchrl_adventurer.envs.snapshot import gym_env_of

    g = gym_env_of(env)
    assert isinstance(g, gym.Env)
    from datetime import timedelta

    from torchrl.weight_update import _ray

    from torchrl_adventurer._compat import set_ray_weight_sync_timeout

    set_ray_weight_sync_timeout(600)
    assert _ray._DIST_TIMEOUT == timedelta(seconds=600)  # read when TorchRL builds a Ray weight-sync process group
    tl = g
    while not isinstance(tl, gym.wrappers.TimeLimit):
        tl = tl.env
    assert elapsed_steps(tl) == 0 and set(robot_obs(g.unwrapped)) == {"observation", "achieved_goal", "desired_goal"}


def test_the_resettable_parts_are_exported_from_envs():
    import importlib

    import torchrl_adventurer.envs as envs
    from torchrl_adventurer.envs import memory

    snapshots = importlib.import_module("torchrl_adventurer.envs.snapshot")  # the name `snapshot` is the function now
    assert envs.snapshot is snapshots.snapshot and envs.restore is snapshots.restore
    assert envs.NoveltyMemory is memory.NoveltyMemory and envs.ResetToNovelState is memory.ResetToNovelState
    assert {"snapshot", "restore", "EnvSnapshot", "NoveltyMemory", "ResetToNovelState"} <= set(envs.__all__)
