"""PPO + Adventurer (Liu & Liu, arXiv 2503.18612, Algorithm 1) on the paper's tasks.

    python recipes/ppo_adventurer.py env=montezuma novelty=bigan total_frames=65536 output_dir=runs/mz

Every config key (``torchrl_adventurer.config.PPOConfig``) can be set as key=value.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import torch
import tqdm
from torchrl.objectives import ClipPPOLoss
from torchrl.record.loggers import get_logger

from torchrl_adventurer.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from torchrl_adventurer.config import parse_cli, parse_overrides
from torchrl_adventurer.envs import IntrinsicReturnNorm, IntrinsicRewardNorm
from torchrl_adventurer.envs.factory import make_env, make_single_env, task_spec
from torchrl_adventurer.models import make_models
from torchrl_adventurer.novelty import NoveltyTrainer
from torchrl_adventurer.objectives import DualGAE
from torchrl_adventurer.maps import plot_minigrid_maps
from torchrl_adventurer.plotting import plot_runs
from torchrl_adventurer.training import DIAGNOSTICS, ExplorationMetrics, Familiarity, estimator_input, evaluate, exploration_metrics, make_collector, make_novelty, warm_up_normalizer


def _truncate_csv(run_dir: Path, last_step: int) -> None:
    """Drop CSV rows logged after the checkpoint we resume from (no duplicates)."""
    for f in (run_dir / "csv" / "scalars").rglob("*.csv"):
        rows = [r for r in f.read_text().splitlines() if r and float(r.split(",")[0]) <= last_step]
        f.write_text("".join(r + "\n" for r in rows))


def _explained_variance(pred: torch.Tensor, target: torch.Tensor) -> float:
    return float(1 - (target - pred).var() / target.var().clamp_min(1e-8))


def main(argv: list[str] | None = None) -> Path:
    cfg = parse_cli(sys.argv[1:]) if argv is None else parse_overrides(argv)
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    ckpt = load_checkpoint(cfg.resume) if cfg.resume else None
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))

    # env -> models -> novelty transforms
    spec = task_spec(cfg.env)
    spec_env = make_env(cfg.env, num_envs=1, seed=cfg.seed)
    actor, critic, loss_critic = (m.to(cfg.device) for m in make_models(spec_env.observation_spec, spec_env.action_spec, image_key=spec.obs_key if spec.image else None))
    novelty = make_novelty(cfg, spec_env)
    spec_env.close()
    decay = cfg.intrinsic_norm_decay or None
    reward_norm = IntrinsicRewardNorm(decay=decay) if cfg.intrinsic_norm == "eq5" else IntrinsicReturnNorm(gamma=cfg.gamma_int, decay=decay)

    # losses, advantage, optimisers
    gae = DualGAE(critic, gamma_ext=cfg.gamma_ext, gamma_int=cfg.gamma_int, lmbda=cfg.lmbda, beta=cfg.beta if novelty else 0.0, episodic_intrinsic=cfg.episodic_intrinsic, shifted=True)
    loss_fn = ClipPPOLoss(actor, loss_critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coef, critic_coeff=cfg.critic_coef, normalize_advantage=True)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.lr, eps=1e-5)
    trainer = NoveltyTrainer(novelty.estimator) if novelty else None
    familiarity = Familiarity()

    frames, iteration = 0, 0
    metrics = ExplorationMetrics()
    if ckpt is not None:
        actor.load_state_dict(ckpt["actor"]), critic.load_state_dict(ckpt["critic"]), optim.load_state_dict(ckpt["optim"])
        reward_norm.load_state_dict(ckpt["reward_norm"])
        if novelty:
            novelty.estimator.load_state_dict(ckpt["estimator"]), trainer.load_state_dict(ckpt["novelty_optim"])
        frames, iteration = int(ckpt["frames"]), int(ckpt["iteration"])
        metrics.load_state_dict(ckpt["metrics"])
        set_rng_state(ckpt["rng"])
        _truncate_csv(out, frames)
    if frames >= cfg.total_frames:
        raise ValueError(f"the checkpoint is at {frames} frames already: raise total_frames above it to continue")
    warmup = warm_up_normalizer(cfg, novelty) if novelty and ckpt is None else 0  # a checkpoint holds the normaliser

    collector = make_collector(cfg, actor, novelty, total_frames=cfg.total_frames - frames)
    eval_env = make_single_env(cfg.env, seed=cfg.seed + 10_000, sticky_prob=cfg.sticky_prob, max_episode_steps=cfg.max_episode_steps or None, layout_seed=cfg.layout) if cfg.eval_every else None
    logger = get_logger(cfg.logger, logger_name=str(out), experiment_name="csv" if cfg.logger == "csv" else out.name)

    def checkpoint() -> None:
        state = {
            "actor": actor.state_dict(), "critic": critic.state_dict(), "optim": optim.state_dict(),
            "reward_norm": reward_norm.state_dict(), "frames": frames, "iteration": iteration,
            "metrics": metrics.state_dict(), "rng": rng_state(), "config": dataclasses.asdict(cfg),
        }
        if novelty:
            state["estimator"], state["novelty_optim"] = novelty.estimator.state_dict(), trainer.state_dict()
        save_checkpoint(state, out / "checkpoint.pt")

    def learn(batch) -> dict[str, float]:
        """Intrinsic reward, two-stream GAE, PPO epochs, estimator update (Algorithm 1)."""
        logs: dict[str, float] = {}
        # intrinsic reward: score the visited states (single) or read the workers' scores (multi, resettable)
        if novelty:
            if cfg.collector == "single" and not cfg.resettable:
                novelty(batch)  # score the whole batch at once; otherwise the envs did
            batch = reward_norm(batch)
            b, r_i = batch["next", "novelty"], batch["next", "intrinsic_reward"]
            logs.update({"novelty/mean": float(b.mean()), "novelty/intrinsic_reward_mean": float(r_i.mean()),
                         "novelty/intrinsic_reward_std": float(r_i.std()), "novelty/intrinsic_reward_negative": float((r_i < 0).float().mean())})
            logs.update(familiarity.heldout(b))  # this batch's states, scored before they are trained on
        else:
            batch["next", "intrinsic_reward"] = torch.zeros_like(batch["next", "reward"])
        gae(batch)
        logs["train/explained_variance_ext"] = _explained_variance(batch["state_value_ext"], batch["value_target_ext"])
        logs["train/explained_variance_int"] = _explained_variance(batch["state_value_int"], batch["value_target_int"])
        # the two streams as they enter PPO's advantage normalisation: A_e and beta * A_i
        logs["train/advantage_ext_std"] = float(batch["advantage_ext"].std())
        logs["train/advantage_int_std"] = float(gae.beta * batch["advantage_int"].std())

        flat = batch.reshape(-1)
        mb = flat.shape[0] // cfg.num_minibatches
        for _ in range(cfg.ppo_epochs):
            for idx in torch.randperm(flat.shape[0], device=flat.device).split(mb):
                loss = loss_fn(flat[idx])
                total = loss["loss_objective"] + loss["loss_critic"] + loss.get("loss_entropy", 0.0)
                optim.zero_grad(set_to_none=True)
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), cfg.max_grad_norm)
                optim.step()
        logs.update({f"train/{k}": float(loss[k].detach()) for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction") if k in loss.keys()})

        if novelty:  # estimator update on the visited states (Algorithm 1, lines 11-17)
            states = estimator_input(novelty, batch).reshape(-1, *novelty.estimator.observation_shape)
            est_logs = trainer.update(states, fraction=cfg.novelty_fraction, epochs=cfg.novelty_epochs, minibatches=cfg.novelty_minibatches)
            logs.update({f"novelty/{k}": v for k, v in est_logs.items()})
            familiarity.trained(trainer.trained_scores)
            if hasattr(novelty.estimator, "components"):
                l_g, l_d = novelty.estimator.components(states[:512])
                logs["novelty/L_G_mean"], logs["novelty/L_D_mean"] = float(l_g.mean()), float(l_d.mean())
        collector.update_policy_weights_()
        return logs

    bar = tqdm.tqdm(total=cfg.total_frames, initial=frames, unit="frames", disable=not cfg.progress)
    t_start, sps_frames = time.perf_counter(), 0
    for batch in collector:
        t_batch = time.perf_counter()
        batch = batch.to(cfg.device)
        if batch.ndim == 1:  # one env per worker: the workers' [T] rollouts come concatenated; GAE needs [num_envs, T]
            batch = batch.reshape(cfg.num_envs, -1)
        logs: dict[str, float] = metrics(batch)
        if iteration == 0 and warmup:
            logs["time/warmup_frames"] = float(warmup)
        if cfg.policy == "ppo":  # policy=random, the benchmark's floor, trains nothing
            logs.update(learn(batch))
        frames += batch.numel()
        iteration += 1
        sps_frames += batch.numel()
        logs["time/sps"] = sps_frames / (time.perf_counter() - t_start)
        logs["time/update_s"] = time.perf_counter() - t_batch
        for k, v in logs.items():
            logger.log_scalar(k, v, step=frames)
        bar.update(batch.numel())
        bar.set_postfix(ret=logs.get("train/episode_return", float("nan")), sps=int(logs["time/sps"]))
        if eval_env is not None and iteration % cfg.eval_every == 0:
            for k, v in evaluate(cfg, actor, eval_env).items():
                logger.log_scalar(k, v, step=frames)
        if iteration % cfg.checkpoint_every == 0:
            checkpoint()
    checkpoint()
    collector.shutdown()
    bar.close()
    plot_runs([out], out / "curves.png", metrics=(*exploration_metrics(cfg.env), *(DIAGNOSTICS if novelty else DIAGNOSTICS[:1])))
    if spec.family == "minigrid" and cfg.layout_seed >= 0:
        plot_minigrid_maps(cfg.env, metrics.visits, out / "maps.png", estimator=novelty.estimator if novelty else None, layout_seed=cfg.layout_seed, title=f"{cfg.env}, {cfg.novelty}, {frames:,} frames")
    return out


if __name__ == "__main__":
    main()
