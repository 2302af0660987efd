"""Algorithm 1 of Liu & Liu (arXiv 2503.18612): PPO with a novelty bonus, as a trainer.

:class:`AdventurerTrainer` builds a run from a :class:`~torchrl_adventurer.config.PPOConfig`
in one call and runs its loop; ``recipes/ppo_adventurer.py`` is a thin script over it, and
:func:`main` takes the recipe's ``key=value`` arguments.

    >>> from torchrl_adventurer.config import parse_overrides
    >>> small = 'novelty_kwargs={"latent_dim": 8, "hidden": 16, "channels": [8, 8, 8]}'
    >>> cfg = parse_overrides(["env=multiroom", "num_envs=2", "rollout_steps=16", "total_frames=32", small,
    ...                        "obs_norm_warmup=16", "num_minibatches=2", "progress=false", "eval_every=0",
    ...                        "output_dir=/tmp/adventurer_doctest"])
    >>> trainer = AdventurerTrainer(cfg)
    >>> sorted(k for k in trainer.learn(next(iter(trainer.collector))) if k.startswith("novelty/loss_"))
    ['novelty/loss_discriminator', 'novelty/loss_generator', 'novelty/loss_reconstruction']
    >>> trainer.shutdown()
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch
import tqdm
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import ClipPPOLoss
from torchrl.record.loggers import get_logger

from .. import keys as K
from ..checkpoint import Checkpointer, CheckpointError, StopSignals, truncate_csv_logs
from ..collection import make_collector, make_worker_env, resettable_memory, resettable_share
from ..config import PPOConfig, parse_cli, parse_overrides
from ..envs import CombinedNovelty, EpisodicNovelty, IntrinsicReturnNorm, IntrinsicRewardNorm, replace_nonfinite_novelty
from ..envs.factory import make_env, make_single_env
from ..metrics import ExplorationMetrics, Familiarity, ProgressPostfix, advantage_logs, intrinsic_logs
from ..models import make_models, observation_norms
from ..novelty import InverseDynamicsEmbedding, InverseDynamicsLoss, NoveltyTrainer
from ..novelty.base import cpu_computes_bfloat16
from ..objectives import DualGAE
from ..plotting import plot_config_pictures
from .evaluation import evaluate_policy
from .novelty import make_novelty, warm_up_normalizer
from .ppo import minibatch_update, ppo_update
from .timing import PhaseTimer

__all__ = ["AdventurerTrainer", "code_version", "main", "record_start", "train"]

#: novelty_concurrent: the estimator's own generator is seeded with ``seed`` plus this (apart from the envs' seeds)
ESTIMATOR_SEED_OFFSET = 77_000


class AdventurerTrainer:
    """PPO + a novelty bonus: Algorithm 1 of Liu & Liu, arXiv 2503.18612.

    One iteration (:meth:`learn`, on a collected ``[num_envs, T]`` batch):

    1. score the visited states' novelty B(s) (unless the envs did, with the
       resettable premise or worker processes), replacing non-finite scores;
    2. with ``episodic``: E3B's episodic bonus, combined with B(s);
    3. the intrinsic reward: Eq. 5 (``intrinsic_norm=eq5``) or RND's normaliser,
       statistics updated once per batch;
    4. the two-stream advantage A = A_e + beta A_i (:class:`~torchrl_adventurer.objectives.DualGAE`);
    5. PPO epochs over minibatches (TorchRL's ``ClipPPOLoss``);
    6. the estimator's update on the visited states (Algorithm 1, lines 11-17),
       and E3B's inverse-dynamics embedding's on the transitions
       (``episodic_embedding=inverse_dynamics``);
    7. the new weights to the collector's workers.

    With ``policy=random`` and the resettable premise, steps 4 and 5 are left
    out: the estimator trains only to rank the visited states for the memory.
    With ``memory_policy=random``, the episodes started from the memory are
    played at random (:class:`~torchrl_adventurer.models.ExploreFromMemory`)
    and step 5 trains on the others only.

    The resettable premise's memory (Appendix A) lives in the envs
    (:class:`~torchrl_adventurer.envs.ResetToNovelState`) and is filled as they step.
    :meth:`train` runs the loop: metrics, logging, evaluation episodes,
    checkpoints, stop signals, and the run's pictures at the end.

    The constructor builds every part from ``cfg`` in a fixed order (the
    random draws of a seed depend on it): the output folder and its
    ``config.json``, the models, the estimator in its transform, the
    normaliser, the loss, the two-stream GAE, the optimisers, the
    checkpointer (loading ``cfg.resume``), the estimator's warm-up, the
    collector, the evaluation env and the logger.

    Args:
        cfg: the run's settings.
    """

    def __init__(self, cfg: PPOConfig):
        self.cfg = cfg
        self.out = out = Path(cfg.output_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
            record_start(out / "run_info.json", resumed=cfg.resume is not None)
        except OSError as e:
            why = f"output_dir={out} is not writable ({e.strerror}): the run could keep no checkpoint or log there"
            raise CheckpointError(e.errno, why) from e
        torch.manual_seed(cfg.seed)
        task, env_kwargs = cfg.task(), cfg.env_kwargs()

        # env -> models -> novelty transform and intrinsic-reward normaliser
        spec_env = make_env(cfg.env, seed=cfg.seed, **env_kwargs)
        image_key = task.obs_key if task.image else None
        compute_dtype = getattr(torch, cfg.compute_dtype)  # torch.float32 or torch.bfloat16
        if compute_dtype == torch.bfloat16 and cfg.device == "cpu" and cpu_computes_bfloat16() is False:
            warnings.warn(
                "compute_dtype=bfloat16 on a CPU without native bfloat16 (no avx512_bf16 or amx_bf16 in "
                "/proc/cpuinfo): torch emulates it, and a BiGAN step on frames took 7x as long as in float32 on "
                "such a CPU; set compute_dtype=float32",
                stacklevel=2,
            )
        models = make_models(
            spec_env.observation_spec,
            spec_env.action_spec,
            image_key=image_key,
            obs_norm=cfg.policy_obs_norm,
            policy_scale=cfg.policy_scale,
            compute_dtype=compute_dtype,
        )
        self.actor, self.critic, loss_critic = (m.to(cfg.device) for m in models)
        self.obs_norms = observation_norms(self.actor)  # policy_obs_norm: folded in after each update
        self.novelty = novelty = make_novelty(cfg.novelty, spec_env.observation_spec, task, **cfg.estimator_kwargs())
        if novelty:  # on the learner's device: with a GPU, only the learner scores (PPOConfig checks it)
            novelty.to(cfg.device)
        action_spec = spec_env.action_spec
        spec_env.close()
        self.episodic = self.combined = self.embedding = None
        if novelty and cfg.episodic != "none":  # E3B's bonus on an embedding, times (or plus) B(s)
            phi = novelty.estimator  # its own embedding (the BiGAN's E(s), RND's predictor output)
            if cfg.episodic_embedding == "inverse_dynamics":  # E3B's, trained below on the batches' transitions
                phi = self.embedding = InverseDynamicsEmbedding(novelty.estimator.observation_shape, action_spec)
                phi.to(cfg.device)
            self.episodic = EpisodicNovelty(
                phi, in_keys=novelty.in_keys, ridge=cfg.episodic_ridge, last_frames=novelty.last_frames
            )
            self.combined = CombinedNovelty(mode=cfg.episodic)
        signal = K.COMBINED_NOVELTY if self.episodic else K.NOVELTY  # what the normaliser turns into r_i
        decay = cfg.intrinsic_norm_decay
        self.reward_norm = (
            IntrinsicRewardNorm([signal, K.REWARD], decay=decay)
            if cfg.intrinsic_norm == "eq5"
            else IntrinsicReturnNorm([signal], gamma=cfg.gamma_int, decay=decay)
        ).to(cfg.device)
        if self.combined is not None:
            self.combined.to(cfg.device)

        # loss, two-stream advantage, optimisers
        self.loss_fn = ClipPPOLoss(
            self.actor,
            loss_critic,
            clip_epsilon=cfg.clip_epsilon,
            entropy_coeff=cfg.entropy_coef,
            critic_coeff=cfg.critic_coef,
            normalize_advantage=True,
        )
        self.beta = cfg.beta if novelty else 0.0
        self.gae = DualGAE(
            self.critic,
            gamma_ext=cfg.gamma_ext,
            gamma_int=cfg.gamma_int,
            lmbda=cfg.lmbda,
            beta=self.beta,
            episodic_intrinsic=cfg.episodic_intrinsic,
            shifted=True,
        )
        self.optim = torch.optim.Adam(self.loss_fn.parameters(), lr=cfg.lr, eps=1e-5)
        # novelty_concurrent: the estimator's update in a thread beside PPO's, drawing from a generator of its own
        self._beside_ppo = ThreadPoolExecutor(1, "estimator-update") if cfg.novelty_concurrent else None
        self.estimator_trainer = (
            NoveltyTrainer(
                novelty.estimator,
                lr=cfg.novelty_lr,
                max_consecutive_failures=cfg.novelty_max_failures,
                joint_step=cfg.novelty_joint_step,
                compute_dtype=compute_dtype,
                generator=(
                    torch.Generator(cfg.device).manual_seed(cfg.seed + ESTIMATOR_SEED_OFFSET)
                    if cfg.novelty_concurrent
                    else None
                ),
            )
            if novelty
            else None
        )
        if self.embedding is not None:
            self.embedding_loss = InverseDynamicsLoss(self.embedding)
            self.embedding_optim = torch.optim.Adam(self.embedding.parameters(), lr=cfg.lr, eps=1e-5)
        self.metrics, self.familiarity = ExplorationMetrics(), Familiarity()
        self.timer = PhaseTimer()  # seconds per phase of each batch, logged as time/<phase>_s

        # checkpoints: the stateful parts, and what a checkpoint must come from to resume this run
        parts = dict(
            actor=self.actor,
            critic=self.critic,
            optim=self.optim,
            reward_norm=self.reward_norm,
            metrics=self.metrics,
            **(dict(estimator=novelty.estimator, novelty_optim=self.estimator_trainer) if novelty else {}),
            **(dict(combined_novelty=self.combined) if self.combined is not None else {}),
            **(dict(embedding=self.embedding, embedding_optim=self.embedding_optim) if self.embedding else {}),
        )
        shape = list(novelty.estimator.observation_shape) if novelty else None
        run = dict(env=cfg.env, novelty=cfg.novelty, observation_shape=shape)
        self.ckpt = Checkpointer(out / "checkpoint.pt", parts, run=run)
        counters = self.ckpt.load(cfg.resume) if cfg.resume else {"frames": 0, "iteration": 0}
        self.frames, self.iteration = counters["frames"], counters["iteration"]
        if cfg.resume:
            truncate_csv_logs(out, self.frames)  # a resumed run logs no step twice
        if self.frames >= cfg.total_frames:
            raise ValueError(
                f"the checkpoint is at {self.frames} frames already: raise total_frames above it to continue"
            )
        self.warmup = 0
        if novelty and not cfg.resume:  # a checkpoint holds the normaliser
            warm_env = make_env(
                cfg.env, num_envs=cfg.num_envs, seed=cfg.seed + 50_000, vector=cfg.vector_env, **env_kwargs
            )
            self.warmup = warm_up_normalizer(
                novelty, warm_env, steps_per_env=cfg.obs_norm_warmup, rollout_steps=cfg.rollout_steps
            )
        self.collector = self._make_collector(env_kwargs)
        if (novel_states := resettable_memory(self.collector)) is not None:  # both epochs go into the checkpoint
            self.ckpt.add_part("memory", novel_states)  # on resume, loaded from the checkpoint read above
        if (share := resettable_share(self.collector)) is not None:  # memory_probability=auto
            self.ckpt.add_part("reset_share", share)
        self.eval_env = make_single_env(cfg.env, seed=cfg.seed + 10_000, **env_kwargs) if cfg.eval_every else None
        self.logger = get_logger(
            cfg.logger, logger_name=str(out), experiment_name="csv" if cfg.logger == "csv" else out.name
        )

    def _make_collector(self, env_kwargs: dict):
        """Multi workers (and resettable envs) score novelty in their envs, else the learner scores the batch."""
        cfg = self.cfg
        workers = {"multi": cfg.num_workers, "async": 1}.get(cfg.collector) if cfg.policy == "ppo" else None
        ray_collectors = cfg.num_collectors if cfg.collector == "ray" else None
        per_worker = cfg.num_envs // (workers or (ray_collectors or 1) * cfg.num_workers_per_collector)
        in_env = self.novelty if workers or cfg.resettable else None
        memory = (
            dict(
                memory_size=cfg.memory_size,
                memory_weighting=cfg.memory_weighting,
                memory_ranking=cfg.memory_ranking,
                memory_probability=cfg.memory_probability,
                memory_share_rule=cfg.memory_share_rule,
                memory_admission=cfg.memory_admission,
                epoch_length=per_worker * cfg.rollout_steps,
            )
            if cfg.resettable
            else {}
        )
        env_fn = functools.partial(
            make_worker_env,
            name=cfg.env,
            num_envs=per_worker,
            seed=cfg.seed,
            novelty=in_env,
            clip_reward=cfg.clip_reward,
            vector=cfg.vector_env,
            **memory,
            **env_kwargs,
        )
        return make_collector(
            env_fn,
            self.actor if cfg.policy == "ppo" else None,
            frames_per_batch=cfg.frames_per_batch,
            total_frames=cfg.total_frames - self.frames,
            num_workers=workers,
            asynchronous=cfg.collector == "async",
            novelty=in_env,
            device=cfg.device,
            start_method=cfg.mp_start_method,
            ray_collectors=ray_collectors,
            workers_per_collector=cfg.num_workers_per_collector,
            ray_address=cfg.ray_address,
            explore_from_memory=cfg.memory_policy == "random",
        )

    def learn(self, batch: TensorDictBase) -> dict[str, float]:
        """One update on a collected ``[num_envs, T]`` batch, in Algorithm 1's order
        (see the class docstring); returns what to log."""
        cfg, novelty, timer = self.cfg, self.novelty, self.timer
        logs: dict[str, float] = {}
        if novelty:
            with timer("score"):
                batch = novelty(batch)  # scored unless the envs did it
                logs["novelty/nonfinite_scores"] = float(replace_nonfinite_novelty(batch))
            if self.episodic is not None:  # the envs' episodes, carried on from the previous batch
                with timer("episodic"):
                    batch = self.combined(self.episodic(batch))
            with timer("normalise"):
                batch = self.reward_norm(batch)  # Eq. 5 (or RND's), statistics updated once per batch
                logs.update(intrinsic_logs(batch), **self.familiarity.heldout(batch["next", K.NOVELTY]))
        else:
            batch["next", K.INTRINSIC_REWARD] = torch.zeros_like(batch["next", K.REWARD])
        beside = None
        if cfg.policy == "ppo":  # policy=random (with the premise) trains only the estimator that ranks its states
            with timer("gae"):
                logs.update(advantage_logs(self.gae(batch), self.beta))
            # novelty_concurrent: the estimator's update starts now, beside PPO's; they share no state (PPO reads the
            # batch's rewards and the policy, the update a copy of the visited states and the estimator)
            beside = self._beside_ppo.submit(self._estimator_update, batch) if novelty and self._beside_ppo else None
            with timer("ppo"):
                # memory_policy=random: the episodes from the env's start (1 - train/frames_from_memory of them)
                own = self._policy_steps(batch)
                if own.numel() >= cfg.num_minibatches:
                    ppo = ppo_update(
                        self.loss_fn,
                        self.optim,
                        own,
                        epochs=cfg.ppo_epochs,
                        minibatches=cfg.num_minibatches,
                        max_grad_norm=cfg.max_grad_norm,
                    )
                    logs.update({f"train/{k}": v for k, v in ppo.items()})
                # after the update: the batch was collected and trained on with the old ones
                for norm in self.obs_norms:
                    norm.update(batch.get(K.OBSERVATION))
        if novelty:  # estimator update on the visited states (Algorithm 1, lines 11-17)
            est_logs, seconds = beside.result() if beside is not None else self._estimator_update(batch)
            timer.add("estimator", seconds)  # beside PPO: the update's own time, not the wait for it
            logs.update({f"novelty/{k}": v for k, v in est_logs.items()})
        if self.embedding is not None:
            with timer("embedding"):
                logs.update({f"episodic/{k}": v for k, v in self._embedding_update(batch).items()})
        if cfg.policy == "ppo":  # policy=random runs on collector=single, whose envs score with this estimator
            with timer("sync"):
                self.collector.update_policy_weights_()
        return logs

    def _policy_steps(self, batch: TensorDictBase) -> TensorDictBase:
        """The steps PPO trains on: all of them, or with ``memory_policy=random`` those of the episodes from
        the env's start (the memory's were played at random); their advantages are the full batch's."""
        if self.cfg.memory_policy == "policy":
            return batch
        return batch[~batch.get(K.RESET_FROM_MEMORY).reshape(batch.shape)]

    def _estimator_update(self, batch: TensorDictBase) -> tuple[dict[str, float], float]:
        """The estimator's update on the batch's visited states, and its diagnostics: their logs and its seconds."""
        start, cfg, novelty = time.perf_counter(), self.cfg, self.novelty
        states = novelty.visited_states(batch)
        if self._beside_ppo is not None:  # PPO reads the batch meanwhile: train on a copy of its states
            states = states.clone()
        logs = self.estimator_trainer.update(
            states, fraction=cfg.novelty_fraction, epochs=cfg.novelty_epochs, minibatches=cfg.novelty_minibatches
        )
        self.familiarity.trained(self.estimator_trainer.trained_scores)
        logs.update(novelty.estimator.diagnostics(states[:512]))
        return logs, time.perf_counter() - start

    def _embedding_update(self, batch: TensorDictBase) -> dict[str, float]:
        """One pass of E3B's inverse-dynamics loss over the batch's transitions, in
        ``num_minibatches`` minibatches, on what the estimator sees of each observation."""
        key, frames = self.novelty.in_keys[0], self.novelty.last_frames
        obs, nxt = batch.get(key), batch.get(("next", key))
        if frames is not None:
            obs, nxt = obs[..., -frames:, :, :], nxt[..., -frames:, :, :]
        transitions = TensorDict(
            {K.OBSERVATION: obs, "action": batch.get("action"), "next": {K.OBSERVATION: nxt}}, batch.batch_size
        )
        self.embedding.update_normalizer(nxt)
        return minibatch_update(
            self.embedding_loss,
            self.embedding_optim,
            transitions,
            epochs=1,
            minibatches=self.cfg.num_minibatches,
            max_grad_norm=self.cfg.max_grad_norm,
            logs=("loss_inverse_dynamics", "accuracy"),
        )

    def train(self) -> Path:
        """Run to ``total_frames`` (or a stop signal), checkpoint, draw the run's pictures; returns the output folder.

        SIGINT / SIGTERM: checkpoint at the next batch boundary and return; the
        collector (its worker processes, Ray) shuts down on an exception too."""
        cfg, ckpt = self.cfg, self.ckpt
        bar = tqdm.tqdm(total=cfg.total_frames, initial=self.frames, unit="frames", disable=not cfg.progress)
        postfix = ProgressPostfix()
        t_start, sps_frames = time.perf_counter(), 0
        t_ready = t_start  # when the loop last asked the collector for a batch
        with StopSignals() as stop:
            try:
                for batch in self.collector:
                    t_batch = time.perf_counter()
                    self.timer.add("collect", t_batch - t_ready)
                    batch = batch.to(cfg.device)
                    with self.timer("metrics"):
                        logs: dict[str, float] = self.metrics(batch)
                    if self.iteration == 0 and self.warmup:
                        logs["time/warmup_frames"] = float(self.warmup)
                    if cfg.policy == "ppo" or self.novelty:  # policy=random without the premise trains nothing
                        logs.update(self.learn(batch))
                    self.frames, self.iteration = self.frames + batch.numel(), self.iteration + 1
                    sps_frames += batch.numel()
                    now = time.perf_counter()
                    logs.update({"time/sps": sps_frames / (now - t_start), "time/update_s": now - t_batch})
                    logs.update(self.timer.pop())
                    if self.eval_env is not None and self.iteration % cfg.eval_every == 0:
                        logs.update(evaluate_policy(self.actor, self.eval_env, max_steps=cfg.eval_max_steps))
                    for k, v in logs.items():
                        self.logger.log_scalar(k, v, step=self.frames)
                    bar.update(batch.numel())
                    bar.set_postfix(postfix(logs), refresh=False)
                    if self.iteration % cfg.checkpoint_every == 0:
                        ckpt.save(frames=self.frames, iteration=self.iteration)
                    if stop.requested:
                        print(
                            f"{stop.requested}: stopped at {self.frames:,} frames; resume={ckpt.path}", file=sys.stderr
                        )
                        break
                    t_ready = time.perf_counter()
                ckpt.save(frames=self.frames, iteration=self.iteration)
            finally:
                self.shutdown()
                bar.close()
        if cfg.pictures:
            plot_config_pictures(
                self.out, cfg, self.metrics, self.frames, estimator=self.novelty.estimator if self.novelty else None
            )
        return self.out

    def shutdown(self) -> None:
        """Stop the collector (its worker processes, a Ray instance it started) and the estimator's update thread."""
        if self._beside_ppo is not None:
            self._beside_ppo.shutdown(wait=True)
        self.collector.shutdown()


def code_version() -> dict:
    """The package's commit (``git rev-parse HEAD`` of its checkout; ``None`` outside one), whether
    the checkout had uncommitted changes, and the versions of the libraries a run depends on."""
    import subprocess

    import tensordict
    import torchrl

    from .. import __version__

    root = Path(__file__).resolve().parents[2]

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    status = git("status", "--porcelain", "--untracked-files=no")
    return {
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
        "torchrl_adventurer": __version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
    }


def record_start(path: Path, *, resumed: bool) -> None:
    """Append this start of a run (the code it runs, whether it resumes) to ``run_info.json``:
    a resumed run keeps the record of every start."""
    info = json.loads(path.read_text()) if path.is_file() else {"starts": []}
    info["starts"].append({**code_version(), "resumed": resumed, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    path.write_text(json.dumps(info, indent=2))


def train(cfg: PPOConfig) -> Path:
    """Build an :class:`AdventurerTrainer` from ``cfg`` and run it; returns the output folder."""
    return AdventurerTrainer(cfg).train()


def main(argv: list[str] | None = None) -> Path:
    """The recipe's entry point: ``key=value`` arguments (``sys.argv`` when ``None``,
    with ``--help``), then :func:`train`."""
    cfg = parse_cli(sys.argv[1:]) if argv is None else parse_overrides(argv)
    return train(cfg)
