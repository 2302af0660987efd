"""Typed recipe configuration with ``key=value`` command-line overrides."""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Literal

__all__ = ["PPOConfig", "parse_overrides"]


#: the config's key groups, in the order ``--help`` prints them
GROUPS = {
    "env": ("env", "layout_seed", "minigrid_obs", "sticky_prob", "max_episode_steps", "clip_reward", "seed"),
    "collector": (
        "policy",
        "total_frames",
        "num_envs",
        "rollout_steps",
        "collector",
        "vector_env",
        "num_workers",
        "mp_start_method",
        "num_collectors",
        "ray_address",
        "num_workers_per_collector",
        "device",
        "compute_dtype",
    ),
    "novelty": (
        "novelty",
        "novelty_kwargs",
        "alpha",
        "beta",
        "gamma_int",
        "episodic_intrinsic",
        "intrinsic_norm",
        "intrinsic_norm_decay",
        "novelty_epochs",
        "novelty_fraction",
        "novelty_minibatches",
        "novelty_lr",
        "novelty_max_failures",
        "novelty_joint_step",
        "novelty_concurrent",
        "obs_norm_warmup",
        "episodic",
        "episodic_ridge",
        "episodic_embedding",
        "resettable",
        "memory_size",
        "memory_weighting",
        "memory_ranking",
        "memory_probability",
        "memory_share_rule",
        "memory_policy",
        "memory_admission",
    ),
    "ppo": (
        "lr",
        "gamma_ext",
        "lmbda",
        "ppo_epochs",
        "num_minibatches",
        "clip_epsilon",
        "entropy_coef",
        "critic_coef",
        "max_grad_norm",
        "policy_obs_norm",
        "policy_scale",
    ),
    "logging": (
        "output_dir",
        "logger",
        "progress",
        "pictures",
        "eval_every",
        "eval_max_steps",
        "checkpoint_every",
        "resume",
    ),
}

#: keys whose none means the task's setting (``TaskSpec.ppo``, from ``envs.factory.PPO_DEFAULTS``)
TASK_KEYS = (
    "lr",
    "gamma_ext",
    "ppo_epochs",
    "num_minibatches",
    "clip_epsilon",
    "entropy_coef",
    "policy_obs_norm",
    "policy_scale",
)

#: keys renamed since earlier versions, for a clear error
RENAMED = {"extra": "novelty_kwargs"}


@dataclass
class PPOConfig:
    """PPO + novelty recipe settings, in the groups of :data:`GROUPS`. Sources:
    the paper (alpha, beta), RND (Burda et al. 2018: discounts, two critics,
    25 % estimator sub-sample), CleanRL's ``ppo_atari`` /
    ``ppo_continuous_action`` (PPO numbers). Optional settings are ``None``
    (``key=none`` on the command line)."""

    # ---- env
    env: str = "montezuma"
    """task: montezuma, gravitar, solaris, fetch_pick_and_place,
    hand_manipulate_block, a MiniGrid task (multiroom, doorkey16,
    keycorridor_s3r3, obstructedmaze_1dl, doorkey8), or a gymnasium id
    (``ALE/...``, ``Fetch...``, ``Hand...``, ``MiniGrid-...``)"""
    layout_seed: int | None = 1
    """MiniGrid: every episode on the layout of this seed (the singleton
    setting); none, a new layout every episode (procedural)"""
    minigrid_obs: Literal["pixels", "symbolic"] = "pixels"
    """MiniGrid: what the policy and the estimator see of the agent's 7 x 7
    view: its pixels (28 x 28 x 3), or ``symbolic``, its cells' (object,
    colour, state) encodings as 20 one-hot planes, the observation RIDE,
    NovelD and E3B report MiniGrid results on; the networks size themselves
    from it"""
    sticky_prob: float = 0.25
    """Atari sticky-action probability (Machado et al. 2018)"""
    max_episode_steps: int | None = None
    """episode cap in agent steps; none: the env's default (Atari 4500, Fetch 50, Hand 100)"""
    clip_reward: bool = True
    """sign-clip the extrinsic reward PPO (and Eq. 5's mu(r_e)) sees on Atari,
    as RND and CleanRL do; ``train/episode_return`` stays the game score"""
    seed: int = 0
    # ---- collector
    policy: Literal["ppo", "random"] = "ppo"
    """``random``: a uniform-random policy that trains nothing (the exploration
    benchmark's floor; needs ``novelty=none``, or ``resettable=true``: then the
    estimator trains on the visited states only to rank them for the premise's
    memory, the control that tells the premise's states from the learned policy)"""
    total_frames: int = 65_536
    """env steps to collect (agent steps; Atari frameskip 4 inside)"""
    num_envs: int = 8
    """envs stepped together (per collector in total)"""
    rollout_steps: int = 128
    """steps per env per batch (batch = num_envs * rollout_steps)"""
    collector: Literal["single", "multi", "ray", "async"] = "single"
    """``single``: one Collector; ``multi``: MultiSyncCollector with ``num_workers`` processes (workers score
    novelty); ``ray``: TorchRL's RayCollector with ``num_collectors`` remote collectors (the learner scores the
    batch; the workers do with ``resettable=true``); ``async``: one worker process (TorchRL's
    MultiAsyncCollector) collects and scores the next batch while the learner updates on this one: each
    batch starts with the policy and estimator of one update before, and takes the newest from when they
    arrive (at most one update behind; PPO's ratio is taken against the stored log-probs). Workers get the
    estimator's and the policy's weights through TorchRL weight-sync schemes after each update"""
    vector_env: bool = True
    """step each collector's envs in one gymnasium ``SyncVectorEnv`` (the same
    rollouts as a ``SerialEnv``, faster)"""
    num_workers: int = 2
    """``collector=multi``: worker processes, each stepping ``num_envs / num_workers`` envs"""
    mp_start_method: Literal["fork", "spawn", "forkserver"] | None = None
    """``collector=multi`` or ``async``: how worker processes start; none: TorchRL's default (spawn, unless the
    program set a start method)"""
    num_collectors: int = 2
    """``collector=ray``: remote collectors, each stepping ``num_envs / num_collectors`` envs"""
    ray_address: str | None = None
    """``collector=ray``: none starts a local Ray instance sized to this machine; ``auto`` or ``HOST:PORT``
    joins a cluster started with ``ray start --head``"""
    num_workers_per_collector: int = 1
    """``collector=ray``: env processes per remote collector (a ``ParallelEnv``; learner-side scoring only)"""
    device: str = "cpu"
    """cpu or cuda (``cuda:N``): the policy, the critic, the estimator, the
    normalisers and every update on that device, the envs on CPU; a batch is
    collected onto the device (one observation and one action transfer per
    env step) and stays there. cuda runs with ``collector=single`` and
    ``resettable=false``"""
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    """``bfloat16``: the policy's conv trunk (in collection and in the PPO
    update) and the estimator's training steps compute under
    ``torch.autocast`` in bfloat16, while weights, optimiser states, heads,
    log-probabilities, values, novelty scores and every normaliser stay float32
    (``ImageTrunk``, ``NoveltyTrainer``); with AVX-512 BF16 every arm about
    1.5x faster on Montezuma and 1.05x on MiniGrid (on a CPU without it
    bfloat16 is emulated, and slower). The robotics MLPs are float32 either
    way. What the grids ran: float32"""
    # ---- novelty / intrinsic reward
    novelty: str = "bigan"
    """novelty estimator by registry name, registry names joined by ``+`` for an ensemble of them
    (``bigan+rnd``: standardised scores, averaged; ``novelty_kwargs={"combine":"max"}`` for their max,
    ``{"standardize":"scale"}`` for scores over their running std without centring, non-negative),
    or ``none`` for plain PPO"""
    novelty_kwargs: dict = field(default_factory=dict)
    """estimator keyword arguments, e.g. ``novelty_kwargs={"latent_dim":32}`` (JSON)"""
    alpha: float = 0.9
    """weight of L_G in B(s) (Eq. 4, the paper)"""
    beta: float = 0.3
    """weight of the intrinsic advantage (the paper)"""
    gamma_int: float = 0.99
    episodic_intrinsic: bool | Literal["bootstrap"] = False
    """what the intrinsic return does at an episode end: false (RND's): it runs on across it; true: it stops, as
    the extrinsic one does; ``bootstrap``: it stops and takes the value of the episode's last state, as at a
    truncation. With ``resettable=true`` an end restores one of the memory's novel states, so a return that runs on
    pays the agent for ending its episodes, and one that stops charges it for them"""
    intrinsic_norm: Literal["eq5", "rnd"] = "eq5"
    """``eq5``: the paper's (B - mu(B) + mu(r_e)) / sigma(B) over every step so
    far; ``rnd``: B / running std of the discounted intrinsic return (RND). Any
    estimator takes either."""
    intrinsic_norm_decay: float | None = None
    """window of the normaliser's statistics: none, all-time (the paper's and
    RND's); in (0, 1), each batch multiplies the weight of the past by it"""
    novelty_epochs: int = 4
    """passes over a fresh ``novelty_fraction`` of each batch
    (``NoveltyTrainer.update``); with the defaults, 16 steps of 64 per
    1,024-state batch, CleanRL's RND schedule"""
    novelty_fraction: float = 0.25
    """fraction of each batch the estimator trains on per pass (RND: 25 %)"""
    novelty_minibatches: int = 4
    """estimator steps per pass (CleanRL: one per PPO minibatch)"""
    novelty_lr: float | None = None
    """the estimator's Adam learning rate; none: the estimator's own defaults per parameter group"""
    novelty_max_failures: int = 10
    """estimator updates in a row that may be rolled back for a non-finite loss or gradient before the run stops"""
    novelty_joint_step: bool = False
    """true: each estimator step takes every parameter group's gradient from one
    forward pass, then steps them all (simultaneous steps; the BiGAN's D and
    E/G share one pass of E, G and D); false: alternating steps, D first, each
    group's losses recomputed (``NoveltyTrainer``), what the grids ran"""
    novelty_concurrent: bool = False
    """true: the estimator's update runs in a thread beside the PPO update (they read the same batch and
    share no state), so on two cores one does not wait for the other; its random draws come from its own
    generator (seeded from ``seed``, checkpointed), so a run repeats, but not the draws of a run with
    false. Run it with ``OMP_NUM_THREADS=1`` (each thread on one core)"""
    obs_norm_warmup: int = 6400
    """random-agent steps per env that fill the estimator's input normaliser
    before the first scored batch (RND / CleanRL: 50 x 128); not counted in
    ``total_frames``. 0: no warm-up (the first batch is then scored on raw
    inputs)"""
    episodic: Literal["none", "product", "sum"] = "none"
    """E3B's elliptical episodic bonus (Henaff et al. 2022) on the estimator's embedding
    (the BiGAN's E(s), RND's predictor output), combined with the global novelty:
    ``product`` B(s) * b(s) (Henaff et al. 2023), ``sum`` each over its running mean;
    the normaliser then takes the combination. none: the global novelty alone"""
    episodic_ridge: float = 0.1
    """lambda of the episodic bonus's ridge ``lambda I`` (E3B: 0.1)"""
    episodic_embedding: Literal["estimator", "inverse_dynamics"] = "estimator"
    """what the episodic bonus measures states in: ``estimator``, the estimator's own
    embedding; ``inverse_dynamics``, E3B's encoder, trained to predict the action between
    two states (one pass of ``num_minibatches`` minibatches per batch at ``lr``)"""
    resettable: bool = False
    """the resettable premise (Appendix A): start episodes from the most novel
    states of the previous epoch (one epoch = one batch)"""
    memory_size: int = 64
    """K, states kept per epoch and collector process"""
    memory_weighting: Literal["uniform", "novelty"] = "uniform"
    memory_ranking: Literal["novelty", "uniform"] = "novelty"
    """what ranks a visited state for the memory: ``novelty``, the estimator's (Appendix A); ``uniform``, a
    random draw per state, so the memory keeps K states drawn uniformly from the epoch's (the control that
    tells the estimator's ranking from restoring any visited state; the logged memory novelty is then those
    draws)"""
    memory_probability: float | Literal["auto"] = 1.0
    """chance that a reset starts from a memory state (from the second epoch on); ``auto``: a share that
    adapts each epoch, within [0.1, 0.9] (``goal_learned``: 1 until it switches), by ``memory_share_rule``
    (``envs.AdaptiveResetShare``).
    1.0 (Appendix A) starts every episode from memory, so once the start is
    familiar the policy never trains from it (MiniGrid's resettable arm learns
    the goal from memory states, not from the env's start); below 1 the other
    episodes start where the env starts"""
    memory_share_rule: Literal["new_states", "success_gap", "start_success", "goal_learned"] = "goal_learned"
    """``memory_probability=auto``'s rule (default ``goal_learned``, the one the grids keep): ``new_states``,
    from 0.5 towards the share of fresh-start episodes that reach no state above the memory's bar;
    ``success_gap``, 0.9 while episodes from the env's start succeed as often as those from the memory, lower
    as they lag (0.1 when none succeeds);
    ``start_success``, 0.9 until an episode succeeds, then 0.1 + 0.8 x the start's success rate;
    ``goal_learned``, 1 (Appendix A) until half the memory's episodes reach the goal flag (never on Atari,
    which has none), then 0.1 + 0.8 x the start's success rate"""
    memory_policy: Literal["policy", "random"] = "policy"
    """who acts in the episodes that start from the memory: ``policy``, the PPO policy, which trains on them as on
    every other (Appendix A); ``random``, uniform-random actions (Go-Explore's explore phase, Ecoffet et al. 2021)
    while PPO trains on the episodes from the env's start only (the estimator and the memory take every state;
    ``models.ExploreFromMemory``). Needs a share of resets from the env's start (``memory_probability`` below 1,
    or ``auto`` with a rule other than ``goal_learned``) and ``collector=single``"""
    memory_admission: Literal["all", "memory"] = "all"
    """whose states may enter the memory: ``all`` episodes' (Appendix A), or ``memory``, only those of episodes that
    started from it (any episode's while the memory is empty, the first epoch's included), for shares below 1, where
    the states near the env's start grow rare and may score as novel (``envs.ResetToNovelState``'s ``admit_from``;
    on Montezuma it bought keys, not rooms: docs/results.md)"""
    # ---- PPO: none takes the task's setting (envs.factory.PPO_DEFAULTS; --help lists them)
    lr: float | None = None
    """Adam learning rate of the policy and the critics"""
    gamma_ext: float | None = None
    """discount of the extrinsic reward"""
    lmbda: float = 0.95
    ppo_epochs: int | None = None
    """passes over each batch"""
    num_minibatches: int | None = None
    """minibatches each pass splits the batch into"""
    clip_epsilon: float | None = None
    entropy_coef: float | None = None
    critic_coef: float = 0.5
    max_grad_norm: float = 0.5
    policy_obs_norm: bool | None = None
    """vector observations (robotics): the policy and the critic normalise the observation
    per feature by running statistics, folded in after each update (SB3's ``VecNormalize``)"""
    policy_scale: Literal["state", "parameter"] | None = None
    """continuous actions (robotics): ``state``, the policy's MLP outputs the action's scale beside its
    location; ``parameter``, a learned scale per action dimension that does not depend on the state
    (stable-baselines3's, CleanRL's and TorchRL's PPO MuJoCo example's); discrete actions ignore it"""
    # ---- logging, evaluation, checkpoints
    output_dir: str = "runs/adventurer"
    logger: Literal["csv", "tensorboard", "wandb"] = "csv"
    progress: bool = True
    """tqdm progress bar over frames"""
    pictures: bool = True
    """draw the run's pictures when it ends: curves.png, and maps.png or coverage.png; false (a sweep, say)
    leaves them to ``python recipes/plot_curves.py RUN --pictures``, which draws them from the checkpoint"""
    eval_every: int = 10
    """iterations between evaluation episodes (deterministic policy); 0: never"""
    eval_max_steps: int = 1000
    """step cap of an evaluation episode"""
    checkpoint_every: int = 10
    """iterations between checkpoints (and one at the end)"""
    resume: str | None = None
    """path of a checkpoint to continue from"""

    def __post_init__(self):
        self.resolve_task_defaults()
        self.validate()

    def resolve_task_defaults(self) -> None:
        """Set each of :data:`TASK_KEYS` left at none to the task's value
        (``TaskSpec.ppo``); a value given stays. An unknown env resolves as
        Atari, so that :meth:`validate` reports the env and nothing else."""
        from .envs.factory import PPO_DEFAULTS, task_spec

        try:
            family = task_spec(self.env).family
        except ValueError:
            family = "atari"
        for key, value in PPO_DEFAULTS[family].items():
            if getattr(self, key) is None:
                setattr(self, key, value)

    def validate(self) -> None:
        from .collection import ray_scoring_problem
        from .envs.factory import ENV_NAMES, task_spec
        from .novelty import estimator_names, is_estimator_name

        errs = []
        try:
            task = task_spec(self.env)  # a short name, or an ALE/..., Fetch..., Hand... or MiniGrid-... id
        except ValueError:
            task = None
            errs.append(
                f"env={self.env!r} is not one of {', '.join(ENV_NAMES)}, nor an ALE/..., Fetch..., Hand... or "
                "MiniGrid-... id"
            )
        if task is not None and self.minigrid_obs != "pixels" and task.family != "minigrid":
            errs.append(f"minigrid_obs={self.minigrid_obs} is a MiniGrid key, and {self.env} is not a MiniGrid task")
        if self.novelty != "none" and not is_estimator_name(self.novelty):
            errs.append(
                f"novelty={self.novelty!r} is not one of none, {', '.join(estimator_names())}, "
                "or different ones joined by '+' (an ensemble)"
            )
        if self.episodic != "none" and self.novelty == "none":
            errs.append(f"episodic={self.episodic} combines an episodic bonus with the global novelty: set novelty=...")
        if self.episodic == "product" and "+" in self.novelty and self.novelty_kwargs.get("standardize") != "scale":
            errs.append(
                f"episodic=product needs non-negative global novelty, and an ensemble ({self.novelty}) scores in "
                "standard units (negative below its members' means): set episodic=sum, or "
                'novelty_kwargs={"standardize":"scale"} (its members\' scores over their running std, uncentred)'
            )
        if self.episodic_embedding != "estimator" and self.episodic == "none":
            errs.append(
                f"episodic_embedding={self.episodic_embedding} is the episodic bonus's embedding, and episodic=none "
                "computes none: set episodic=product (or sum)"
            )
        if not self.episodic_ridge > 0:
            errs.append(f"episodic_ridge must be positive, got {self.episodic_ridge}")
        counts = (
            "total_frames",
            "num_envs",
            "rollout_steps",
            "num_workers",
            "num_collectors",
            "num_workers_per_collector",
            "ppo_epochs",
            "num_minibatches",
            "checkpoint_every",
            "novelty_minibatches",
            "novelty_epochs",
            "memory_size",
            "novelty_max_failures",
        )
        for name in counts:
            if getattr(self, name) <= 0:
                errs.append(f"{name} must be positive, got {getattr(self, name)}")
        if errs and any(getattr(self, n) <= 0 for n in counts):  # the checks below divide by them
            raise ValueError("bad config: " + "; ".join(errs))
        fractions = ("alpha", "gamma_ext", "gamma_int", "lmbda", "sticky_prob")
        for name in (*fractions, *(() if self.memory_probability == "auto" else ("memory_probability",))):
            if not 0.0 <= getattr(self, name) <= 1.0:
                errs.append(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if not 0.0 < self.novelty_fraction <= 1.0:
            errs.append(f"novelty_fraction must lie in (0, 1], got {self.novelty_fraction}")
        if self.novelty_lr is not None and not self.novelty_lr > 0:
            errs.append(f"novelty_lr must be positive, or none (the estimator's defaults), got {self.novelty_lr}")
        if not self.beta >= 0:
            errs.append(f"beta must be >= 0, got {self.beta}")
        if not self.lr > 0:
            errs.append(f"lr must be positive, got {self.lr}")
        if self.max_episode_steps is not None and self.max_episode_steps <= 0:
            errs.append(f"max_episode_steps must be positive or none (the env's default), got {self.max_episode_steps}")
        if self.layout_seed is not None and self.layout_seed < 0:
            errs.append(f"layout_seed must be >= 0, or none for a new layout every episode, got {self.layout_seed}")
        if self.intrinsic_norm_decay is not None and not 0.0 < self.intrinsic_norm_decay < 1.0:
            errs.append(
                "intrinsic_norm_decay must lie in (0, 1), or be none (all-time statistics), "
                f"got {self.intrinsic_norm_decay}"
            )
        if self.policy_obs_norm and task is not None and task.image:
            errs.append(
                f"policy_obs_norm normalises vector observations, and {self.env} gives images (the conv trunk "
                "scales them by 255): set policy_obs_norm=false"
            )
        if self.obs_norm_warmup < 0:
            errs.append(f"obs_norm_warmup must be >= 0, got {self.obs_norm_warmup}")
        if self.policy == "random" and self.novelty != "none" and not self.resettable:
            errs.append(
                "policy=random trains nothing, and its novelty would rank states only for the resettable premise: "
                "set novelty=none, or resettable=true"
            )
        if self.policy == "random" and self.resettable and self.collector != "single":
            errs.append(
                f"policy=random with the premise scores in this process's envs, and collector={self.collector} "
                "would need the estimator's weights sent without a policy's: set collector=single"
            )
        if self.policy == "random" and self.episodic != "none":
            errs.append(
                f"episodic={self.episodic} shapes the policy's reward, and policy=random learns none: set episodic=none"
            )
        if self.resettable and self.novelty == "none":
            errs.append("resettable=true needs a novelty estimator (novelty=none has no novelty to rank states by)")
        if self.novelty_concurrent and self.novelty == "none":
            errs.append(
                "novelty_concurrent=true runs the estimator's update beside PPO's: set novelty=... (none has none)"
            )
        if not self.resettable and self.memory_ranking != "novelty":
            errs.append("memory_ranking is a resettable=true key: set resettable=true")
        if self.memory_ranking == "uniform" and self.memory_weighting == "novelty":
            errs.append(
                "memory_weighting=novelty samples by the memory's values, and memory_ranking=uniform keeps random "
                "draws there: set memory_weighting=uniform"
            )
        if (
            self.memory_ranking == "uniform"
            and self.memory_probability == "auto"
            and self.memory_share_rule == "new_states"
        ):
            errs.append(
                "memory_share_rule=new_states compares novelty with the memory's lowest value, and "
                "memory_ranking=uniform keeps random draws there: set another memory_share_rule"
            )
        if not self.resettable and self.memory_probability != 1.0:
            errs.append("memory_probability is a resettable=true key: set resettable=true")
        # a rule other than the field's default was asked for (the class attribute is the default)
        if self.memory_share_rule != type(self).memory_share_rule and self.memory_probability != "auto":
            errs.append(
                f"memory_share_rule={self.memory_share_rule} sets an adaptive share: set memory_probability=auto"
            )
        if self.memory_admission != "all" and not self.resettable:
            errs.append("memory_admission is a resettable=true key: set resettable=true")
        if self.memory_policy != "policy":
            if not self.resettable:
                errs.append("memory_policy is a resettable=true key: set resettable=true")
            elif self.policy == "random":
                errs.append("policy=random plays every episode at random already: leave memory_policy=policy")
            elif self.memory_probability == 1.0:
                errs.append(
                    f"memory_policy={self.memory_policy} trains PPO on the episodes from the env's start only, and "
                    "memory_probability=1.0 starts every one from the memory (after the first epoch): set "
                    "memory_probability below 1 (e.g. 0.5)"
                )
            elif self.memory_probability == "auto" and self.memory_share_rule == "goal_learned":
                errs.append(
                    f"memory_policy={self.memory_policy} trains PPO on the episodes from the env's start only, and "
                    "memory_share_rule=goal_learned starts every one from the memory until the memory's episodes "
                    "reach the goal (never on Atari): set a fixed memory_probability (e.g. 0.5), or another rule"
                )
            if self.collector != "single":
                errs.append(
                    f"memory_policy={self.memory_policy} switches the actions per episode in this process's policy, "
                    f"and collector={self.collector} acts in other processes: set collector=single"
                )
        if self.eval_every < 0:
            errs.append(f"eval_every must be >= 0 (0: no evaluation), got {self.eval_every}")
        if self.eval_max_steps <= 0:
            errs.append(f"eval_max_steps must be positive, got {self.eval_max_steps}")
        ray_workers = self.num_collectors * self.num_workers_per_collector
        if self.collector == "ray" and self.num_envs % ray_workers:
            errs.append(
                f"num_envs={self.num_envs} must be a multiple of num_collectors * num_workers_per_collector = "
                f"{ray_workers}"
            )
        ray_problem = ray_scoring_problem(
            worker_side_scoring=self.resettable, workers_per_collector=self.num_workers_per_collector
        )
        if self.collector == "ray" and ray_problem is not None:
            errs.append(ray_problem)
        if self.collector != "ray" and (self.ray_address is not None or self.num_workers_per_collector != 1):
            errs.append("ray_address and num_workers_per_collector are collector=ray keys: set collector=ray")
        if self.collector not in ("multi", "async") and self.mp_start_method is not None:
            errs.append("mp_start_method is a collector=multi (or async) key: set collector=multi")
        if self.collector == "multi" and self.num_envs % self.num_workers:
            errs.append(f"num_envs={self.num_envs} must be a multiple of num_workers={self.num_workers}")
        if (self.num_envs * self.rollout_steps) % self.num_minibatches:
            errs.append(
                f"the batch (num_envs * rollout_steps = {self.num_envs * self.rollout_steps}) "
                f"must split into num_minibatches={self.num_minibatches}"
            )
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            errs.append(f"device={self.device!r} must be cpu or cuda")
        elif self.device != "cpu":
            import torch

            if self.collector != "single" or self.resettable:
                errs.append(
                    f"device={self.device} runs with collector=single and resettable=false: the learner scores each "
                    "batch on the GPU, while worker processes and the resettable premise score in the CPU envs"
                )
            elif not torch.cuda.is_available():
                errs.append(
                    f"device={self.device} but torch sees no CUDA GPU (torch {torch.__version__}, "
                    f"built for CUDA {torch.version.cuda}): install a CUDA build of torch on a GPU machine, "
                    "or device=cpu"
                )
        if errs:
            raise ValueError("bad config: " + "; ".join(errs))

    @property
    def frames_per_batch(self) -> int:
        return self.num_envs * self.rollout_steps

    def env_kwargs(self) -> dict:
        """What ``make_single_env`` / ``make_env`` take from this config."""
        return dict(
            sticky_prob=self.sticky_prob,
            max_episode_steps=self.max_episode_steps,
            layout_seed=self.layout_seed,
            minigrid_obs=self.minigrid_obs,
        )

    def task(self):
        """The env's :class:`~torchrl_adventurer.envs.factory.TaskSpec`, with the observation ``minigrid_obs`` picks."""
        from .envs.factory import task_spec

        return task_spec(self.env, minigrid_obs=self.minigrid_obs)

    def estimator_kwargs(self) -> dict:
        """What ``make_estimator`` takes: ``novelty_kwargs``, and alpha for the BiGAN."""
        return {**({"alpha": self.alpha} if "bigan" in self.novelty.split("+") else {}), **self.novelty_kwargs}


def _kind(tp) -> str:
    """How ``--help`` and the errors name a config type: ``float or auto``, ``int or none``, ``a | b``."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) is Literal:
        return " | ".join(map(str, args))
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " or ".join([*(_kind(a) for a in args), *(["none"] if type(None) in typing.get_args(tp) else [])])
    return getattr(tp, "__name__", str(tp))


def _convert(name: str, tp, raw: str):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType) and type(None) not in args:  # e.g. float | Literal["auto"]
        if any(raw in typing.get_args(a) for a in args if typing.get_origin(a) is Literal):
            return raw
        for inner in (a for a in args if typing.get_origin(a) is not Literal):
            try:
                return _convert(name, inner, raw)
            except ValueError:
                pass
        raise ValueError(f"{name}={raw!r}: expected {_kind(tp)}")
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        if raw.lower() in ("none", "null", ""):
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(name, inner, raw)
    if origin is Literal:
        if raw not in typing.get_args(tp):
            raise ValueError(f"{name}={raw!r}: choose one of {', '.join(typing.get_args(tp))}")
        return raw
    if tp is bool:
        low = raw.lower()
        if low not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(f"{name}={raw!r}: expected true or false")
        return low in ("true", "1", "yes")
    if tp is int:
        value = float(raw)
        if not value.is_integer():
            raise ValueError(f"{name}={raw!r}: expected an integer")
        return int(value)
    if tp is float:
        return float(raw)
    if tp is dict or origin is dict:
        value = json.loads(raw)
        if not isinstance(value, dict):
            raise ValueError(f"{name}={raw!r}: expected a JSON object")
        return value
    return raw


def parse_overrides(args: list[str], base: PPOConfig | None = None) -> PPOConfig:
    """Apply ``key=value`` arguments to a config; unknown keys and bad values raise.

    >>> parse_overrides(["env=fetch_pick_and_place", "total_frames=4096", "progress=false"]).total_frames
    4096
    """
    hints = typing.get_type_hints(PPOConfig)
    values = dataclasses.asdict(base) if base is not None else {}
    for arg in args:
        if "=" not in arg:
            raise ValueError(f"argument {arg!r} is not key=value")
        key, raw = arg.split("=", 1)
        if key in RENAMED:
            raise ValueError(f"config key {key!r} is now {RENAMED[key]!r}")
        if key not in hints:
            raise ValueError(f"unknown config key {key!r}; known keys: {', '.join(hints)}")
        try:
            values[key] = _convert(key, hints[key], raw)
        except (ValueError, json.JSONDecodeError) as e:
            raise ValueError(f"bad value for {key}: {e}") from None
    return PPOConfig(**values)


def config_help() -> str:
    """Every config key with its type, default and doc (the attribute
    docstrings of :class:`PPOConfig`), one key a line, for ``--help``."""
    import ast
    import inspect
    import textwrap

    docs: dict[str, str] = {}
    body = ast.parse(textwrap.dedent(inspect.getsource(PPOConfig))).body[0].body
    for node, nxt in zip(body, body[1:] + [None]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(nxt, ast.Expr)
            and isinstance(getattr(nxt, "value", None), ast.Constant)
        ):
            docs[node.target.id] = " ".join(str(nxt.value.value).split())
    from .envs.factory import PPO_DEFAULTS

    hints = typing.get_type_hints(PPOConfig)
    default = PPOConfig()
    lines = ["key=value overrides of torchrl_adventurer.config.PPOConfig (optional keys take none):"]
    for group, names in GROUPS.items():
        lines.append(f"{group}:")
        for name in names:
            kind = _kind(hints[name])
            value = None if name in TASK_KEYS else getattr(default, name)
            doc = docs.get(name, "")
            if name in TASK_KEYS:  # families that share a value are named together
                by_value: dict[str, list[str]] = {}
                for family, settings in PPO_DEFAULTS.items():
                    by_value.setdefault(repr(settings[name]), []).append(family)
                task = ", ".join(f"{' and '.join(families)} {v}" for v, families in by_value.items())
                doc = f"{doc}; none: the task's ({task})"
                doc = doc.lstrip("; ")
            lines.append(f"  {name}={'none' if value is None else repr(value)}  ({kind})" + (f"  {doc}" if doc else ""))
    return "\n".join(lines)


def parse_cli(argv: list[str]) -> PPOConfig:
    """The command line of a recipe: ``--help`` / ``-h`` / ``help`` print
    :func:`config_help` and exit 0; a bad key or value prints one line and
    exits with status 2 (argparse's convention), not a traceback."""
    import sys

    if any(a in ("--help", "-h", "help") for a in argv):
        print(config_help())
        raise SystemExit(0)
    try:
        return parse_overrides(argv)
    except ValueError as e:
        print(f"error: {e} (see --help)", file=sys.stderr)
        raise SystemExit(2) from None
