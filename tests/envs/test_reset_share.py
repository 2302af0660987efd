"""memory_probability=auto: AdaptiveResetShare inside ResetToNovelState, against hand-computed shares."""

import functools

import pytest
import torch
from torchrl.data.tensor_specs import Unbounded
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.transforms import Transform

from torchrl_adventurer.envs import AdaptiveResetShare, EnvSnapshot, NoveltyMemory, ResetToNovelState
from torchrl_adventurer.envs.factory import make_single_env


class _Novelty(Transform):
    """Writes a scripted novelty: constant (nothing is ever new) or rising with every step (everything is)."""

    def __init__(self, rising: bool):
        super().__init__(in_keys=[], out_keys=["novelty"])
        self.rising, self.t = rising, 0

    def _value(self, td):
        self.t += 1
        return torch.full((*td.batch_size, 1), float(self.t) if self.rising else 1.0)

    def _step(self, td, next_td):
        next_td.set("novelty", self._value(next_td))
        return next_td

    def _reset(self, td, td_reset):
        td_reset.set("novelty", self._value(td_reset))
        return td_reset

    def transform_observation_spec(self, spec):
        spec["novelty"] = Unbounded(shape=(*spec.shape, 1))
        return spec


def _env(rising: bool, share: AdaptiveResetShare):
    """MiniGrid episodes of 5 steps, epochs of 10 steps (two episodes each), a 2-state memory."""
    mem = NoveltyMemory(2, epoch_length=10, seed=0)
    reset = ResetToNovelState(mem, probability=share, admit_delay=0)
    return TransformedEnv(
        make_single_env("multiroom", max_episode_steps=5), Compose(EnvSnapshot(), _Novelty(rising), reset)
    ), reset


@pytest.mark.parametrize("rising", [False, True])
def test_the_share_rises_when_fresh_starts_find_nothing_new_and_falls_when_they_do(rising):
    share = AdaptiveResetShare(rule="new_states", initial=0.5, low=0.1, high=0.9, smoothing=0.2)
    env, reset = _env(rising, share)
    td = env.rollout(200, break_when_any_done=False)  # 20 epochs
    from_memory = td["next", "reset_from_memory"][td["next", "done"]].float().mean()
    if rising:  # every state is above the last memory's least novel one: each fresh start reached new states (q = 1)
        assert share.probability == 0.1 and from_memory < 0.5
    else:  # nothing exceeds the bar (q = 0): p <- 0.8 p + 0.2, capped at 0.9 after 5 epochs with a fresh-start episode
        assert share.probability == pytest.approx(0.9) and from_memory > 0.5
    assert reset.probability == share.probability


def test_epochs_without_a_fresh_start_keep_the_share():
    share = AdaptiveResetShare(rule="new_states", initial=0.7)
    share.episode_ended(from_memory=True, reached_new=False)  # a memory episode: not what the rule measures
    share.epoch_ended()
    assert share.probability == 0.7
    share.episode_ended(from_memory=False, reached_new=False)
    share.epoch_ended()
    assert share.probability == pytest.approx(0.8 * 0.7 + 0.2)
    copy = AdaptiveResetShare(rule="new_states")
    copy.load_state_dict(share.state_dict())
    assert copy.probability == share.probability
    # a checkpoint from before the success rules: the epoch's fresh-start count alone
    old = AdaptiveResetShare(rule="new_states")
    old.load_state_dict({"probability": 0.7, "ended": 1, "reached": 0})
    old.epoch_ended()
    assert old.probability == pytest.approx(0.8 * 0.7 + 0.2)
    with pytest.raises(ValueError, match="low <= initial <= high"):
        AdaptiveResetShare(rule="new_states", initial=0.95)


def _epoch(share: AdaptiveResetShare, memory: tuple[int, int], start: tuple[int, int], *, goal: bool = True) -> float:
    """End one epoch in which ``memory`` and ``start`` (episodes, successes) of each kind ended, the successes
    through the task's goal flag (``goal``) or a positive reward; the new share."""
    for from_memory, (n, wins) in ((True, memory), (False, start)):
        for k in range(n):
            share.episode_ended(from_memory=from_memory, reached_new=False, succeeded=k < wins, goal=goal)
    share.epoch_ended()
    return share.probability


def test_the_success_gap_share_trains_from_the_start_while_it_lags_the_memory():
    share = AdaptiveResetShare(rule="success_gap", initial=0.5, low=0.1, high=0.9, smoothing=0.5)

    epoch = functools.partial(_epoch, share)

    assert epoch((0, 0), (0, 0)) == 0.5  # no episode ended: the share stays
    assert epoch((0, 0), (4, 0)) == 0.9  # nothing found yet: explore from the memory
    # running sums of (episodes, successes), w = 0.5: memory (2, 1), start (4 * 0.5, 0) decayed to (1, 0)
    assert epoch((4, 2), (0, 0)) == pytest.approx(0.1)  # the memory succeeds (s_m 0.5), the start not (s_s 0)
    # memory (0.5 * 2 + 0.5 * 4, 0.5 * 1 + 0.5 * 2) = (3, 1.5), s_m 0.5; start (0.5 + 2, 0.5) = (2.5, 0.5), s_s 0.2
    assert epoch((4, 2), (4, 1)) == pytest.approx(0.1 + 0.8 * 0.2 / 0.5)
    assert share.success_rates() == pytest.approx((0.5, 0.2))
    assert epoch((0, 0), (8, 8)) == 0.9  # the start caught up (s_s 4.25 / 5.25 > s_m 0.5): explore again
    copy = AdaptiveResetShare(rule="success_gap")
    copy.load_state_dict(share.state_dict())
    assert copy.success_rates() == share.success_rates() and copy.probability == 0.9
    with pytest.raises(ValueError, match="the checkpoint's success_gap: set memory_share_rule=success_gap"):
        AdaptiveResetShare().load_state_dict(share.state_dict())
    with pytest.raises(
        ValueError, match="rule must be one of new_states, success_gap, start_success, goal_learned, got 'often'"
    ):
        AdaptiveResetShare(rule="often")


class _Outcome(Transform):
    """Scripts each episode's outcome: odd-numbered episodes succeed, through ``is_success`` or, with
    ``by_reward``, without that key and with a positive reward instead (an Atari-like task)."""

    def __init__(self, by_reward: bool):
        super().__init__(in_keys=[], out_keys=[])
        self.by_reward, self.episode = by_reward, 0

    def _step(self, td, next_td):
        won = self.episode % 2 == 1
        if self.by_reward:
            next_td = next_td.exclude("is_success")
            next_td.set("reward", torch.full_like(next_td["reward"], 1.0 if won else 0.0))
        else:
            next_td.set("is_success", torch.full_like(next_td["is_success"], won))
        if next_td["done"].any():
            self.episode += 1
        return next_td


class _Spy(AdaptiveResetShare):
    def __init__(self):
        super().__init__(rule="success_gap")
        self.outcomes, self.goals = [], []

    def episode_ended(self, *, from_memory, reached_new, succeeded=False, goal=False):
        self.outcomes.append(succeeded)
        self.goals.append(goal)
        super().episode_ended(from_memory=from_memory, reached_new=reached_new, succeeded=succeeded, goal=goal)


@pytest.mark.parametrize("by_reward", [False, True])
def test_reset_to_novel_state_tells_the_share_which_episodes_succeeded(by_reward):
    share = _Spy()
    reset = ResetToNovelState(NoveltyMemory(2, epoch_length=10, seed=0), probability=share, admit_delay=0)
    env = TransformedEnv(
        make_single_env("multiroom", max_episode_steps=5),
        Compose(EnvSnapshot(), _Novelty(True), _Outcome(by_reward), reset),
    )
    env.rollout(30, break_when_any_done=False)
    assert share.outcomes == [False, True, False, True, False, True]
    assert share.goals == [not by_reward] * 6  # a positive reward stands in for the goal flag, and says so


def test_the_start_success_share_explores_until_a_success_then_follows_the_starts_rate():
    share = AdaptiveResetShare(rule="start_success", initial=0.5, low=0.1, high=0.9, smoothing=0.5)

    epoch = functools.partial(_epoch, share)

    assert epoch((0, 0), (0, 0)) == 0.5  # no episode ended: the share stays
    assert epoch((4, 0), (4, 0)) == 0.9  # nothing found yet: explore from the memory
    assert epoch((4, 1), (0, 0)) == pytest.approx(0.1) and share.found  # found from the memory; s_s 0 of 1.0
    # start sums (episodes, successes), w = 0.5: (0.5 * 1 + 0.5 * 4, 0.5 * 0 + 0.5 * 3) = (2.5, 1.5), s_s 0.6
    assert epoch((0, 0), (4, 3)) == pytest.approx(0.1 + 0.8 * 0.6)
    # the memory's rate fading does not move it (success_gap's failure): only the start's does
    assert epoch((8, 0), (0, 0)) == pytest.approx(0.1 + 0.8 * 0.6)
    copy = AdaptiveResetShare(rule="start_success")
    copy.load_state_dict(share.state_dict())
    assert copy.found and copy.probability == share.probability


def test_the_goal_learned_share_explores_until_the_memory_learned_the_goal_then_follows_the_starts_rate():
    share = AdaptiveResetShare(rule="goal_learned", low=0.1, high=0.9, smoothing=0.5)

    epoch = functools.partial(_epoch, share)

    assert share.probability == 1.0  # Appendix A's premise from the first epoch
    assert epoch((4, 4), (0, 0), goal=False) == 1.0  # rewards without a goal flag (a key) are not the goal
    # memory sums, w = 0.5: (0.5 * 4 + 0.5 * 4, 0) = (4, 0), then (0.5 * 4 + 0.5 * 4, 0.5 * 1) = (4, 0.5)
    assert epoch((4, 0), (0, 0)) == 1.0
    assert epoch((4, 1), (0, 0)) == 1.0 and not share.switched  # one lucky success: s_m 0.125, still exploring
    # (4, 0.5 * 0.5 + 0.5 * 4) = (4, 2.25): s_m 0.5625 >= 0.5, learned; no start episode yet, s_s none: the floor
    assert epoch((4, 4), (0, 0)) == pytest.approx(0.1) and share.switched
    # start sums: (0.5 * 4, 0.5 * 2) = (2, 1), s_s 0.5
    assert epoch((0, 0), (4, 2)) == pytest.approx(0.1 + 0.8 * 0.5)
    assert epoch((8, 0), (0, 0)) == pytest.approx(0.1 + 0.8 * 0.5)  # latched: the memory's rate fading moves nothing
    copy = AdaptiveResetShare(rule="goal_learned")
    copy.load_state_dict(share.state_dict())
    assert copy.switched and copy.probability == share.probability
    old = AdaptiveResetShare(rule="goal_learned")  # a checkpoint's state from before the rule had its switch
    old.load_state_dict({k: v for k, v in share.state_dict().items() if k != "switched"})
    assert not old.switched
    with pytest.raises(ValueError, match="switch_at must lie in"):
        AdaptiveResetShare(rule="goal_learned", switch_at=0.0)
    with pytest.raises(ValueError, match="explore must lie in"):
        AdaptiveResetShare(rule="goal_learned", explore=1.5)


def test_the_goal_learned_share_is_appendix_a_on_a_task_without_a_goal_flag():
    """Where the env has no ``is_success`` (Atari), rewards never switch the rule: every reset after the first epoch
    starts from the memory, the same episodes, step for step, as ``probability=1``."""

    def rollout(probability):
        mem = NoveltyMemory(2, epoch_length=10, seed=0)
        reset = ResetToNovelState(mem, probability=probability, admit_delay=0)
        env = TransformedEnv(
            make_single_env("multiroom", max_episode_steps=5),
            Compose(EnvSnapshot(), _Novelty(True), _Outcome(by_reward=True), reset),
        )
        env.set_seed(0)
        torch.manual_seed(0)  # the rollout's random actions
        return env.rollout(100, break_when_any_done=False), reset

    share = AdaptiveResetShare(rule="goal_learned")
    adaptive, reset = rollout(share)
    fixed, _ = rollout(1.0)
    flags = adaptive["next", "reset_from_memory"][adaptive["next", "done"]]
    assert flags[2:].all() and not share.switched and reset.probability == 1.0  # half the episodes earned a reward
    assert (adaptive["next", "reward"] > 0).any()
    for key in (("next", "reset_from_memory"), ("next", "pixels"), ("next", "reward"), "action"):
        assert torch.equal(adaptive[key], fixed[key]), key
