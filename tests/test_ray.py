"""collector=ray on a local Ray instance: TorchRL's RayCollector, with the
policy's and (worker-side scoring) the estimator's weights synced through
TorchRL's RayWeightSyncScheme."""

import functools
import subprocess

import pytest
import ray  # a test extra (pyproject.toml): required, not skipped
import torch

from torchrl_adventurer.checkpoint import load_checkpoint
from torchrl_adventurer.collection import make_collector, make_worker_env
from torchrl_adventurer.envs import IntrinsicReturnNorm
from torchrl_adventurer.envs.factory import make_env, task_spec
from torchrl_adventurer.models import make_models
from torchrl_adventurer.novelty import NoveltyTrainer
from torchrl_adventurer.trainers import adventurer as trainer_module
from torchrl_adventurer.trainers import make_novelty

TINY = [
    "num_envs=2",
    "rollout_steps=32",
    "num_minibatches=2",
    "ppo_epochs=1",
    "novelty_minibatches=2",
    "obs_norm_warmup=16",
    "progress=false",
    "pictures=false",
    "eval_every=0",
    'novelty_kwargs={"latent_dim": 8, "hidden": 32, "channels": [8, 8, 8]}',
]


def _no_ray_left() -> bool:
    return not ray.is_initialized() and subprocess.run(["pgrep", "-f", "raylet"], capture_output=True).returncode != 0


def _log_prob(actor, batch):
    with torch.no_grad():
        return actor.get_dist(batch.exclude("action_log_prob").clone()).log_prob(batch["action"])


def _tiny_novelty(env):
    return make_novelty("rnd", env.observation_spec, task_spec("multiroom"), latent_dim=8, hidden=8, channels=(8, 8, 8))


@pytest.mark.parametrize("side", ["learner", "worker"])
def test_ray_batches_use_the_latest_policy_and_estimator(side):
    """Learner-side: the batch arrives unscored, laid out [num_envs, T], and is
    scored as the single-process recipe scores it. Worker-side: the remote
    collectors' novelty equals the learner's estimator score after updates
    that change it (its weights and normaliser arrive through
    RayWeightSyncScheme). Either way each batch's action_log_prob comes from
    the latest policy."""
    env = make_env("multiroom")
    actor = make_models(env.observation_spec, env.action_spec, image_key="pixels").actor
    novelty = _tiny_novelty(env)
    trainer = NoveltyTrainer(novelty.estimator)
    in_env = novelty if side == "worker" else None
    env_fn = functools.partial(make_worker_env, name="multiroom", num_envs=2, vector=True, novelty=in_env)
    collector = make_collector(env_fn, actor, frames_per_batch=256, total_frames=768, ray_collectors=2, novelty=in_env)
    norm = IntrinsicReturnNorm(gamma=0.99)
    try:
        for i, batch in enumerate(collector):  # noqa: B007 (i is checked after the loop)
            assert batch.shape == (4, 64)  # two collectors of two envs, laid out [num_envs, T]
            traj = batch["collector", "traj_ids"]
            done = batch["next", "done"].squeeze(-1)
            assert ((traj[:, 1:] == traj[:, :-1]) | done[:, :-1]).all()  # each row is one env's steps in time order
            torch.testing.assert_close(batch["action_log_prob"], _log_prob(actor, batch), rtol=1e-4, atol=1e-4)
            states = novelty.visited_states(batch)
            if side == "learner":
                assert ("next", "novelty") not in batch.keys(True)
                batch = norm(novelty(batch))  # the single-process recipe's two calls
                assert torch.isfinite(batch["next", "intrinsic_reward"]).all()
            torch.testing.assert_close(
                batch["next", "novelty"].reshape(-1), novelty.estimator.score(states), rtol=1e-4, atol=1e-5
            )
            before = novelty.estimator.score(states)
            novelty.estimator.update_normalizer(states)
            trainer.step(states)
            assert not torch.allclose(before, novelty.estimator.score(states))  # the update changed the scores
            with torch.no_grad():
                for p in actor.parameters():
                    p.add_(0.05 * torch.randn_like(p))
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    assert i == 2 and _no_ray_left()


def test_recipe_with_collector_ray_leaves_checkpoint_metrics_and_curves(tmp_path):
    """One remote collector stepping a ParallelEnv of two worker processes (num_workers_per_collector)."""
    out = trainer_module.main(
        [
            *TINY,
            "env=multiroom",
            "collector=ray",
            "num_collectors=1",
            "num_workers_per_collector=2",
            "total_frames=128",
            f"output_dir={tmp_path}",
            "pictures=true",
        ]
    )
    assert load_checkpoint(out / "checkpoint.pt")["counters"]["frames"] == 128
    rows = (out / "csv" / "scalars" / "novelty" / "mean.csv").read_text().splitlines()
    assert len(rows) == 2 and (out / "curves.png").is_file()
    assert _no_ray_left()


def test_resettable_recipe_on_ray_workers_starts_episodes_from_memory(tmp_path):
    out = trainer_module.main(
        [
            *TINY,
            "env=multiroom",
            "collector=ray",
            "num_collectors=2",
            "resettable=true",
            "memory_size=4",
            "max_episode_steps=10",
            "rollout_steps=16",
            "total_frames=128",
            f"output_dir={tmp_path}",
        ]
    )
    rows = (out / "csv" / "scalars" / "train" / "episodes_from_memory.csv").read_text().splitlines()
    fractions = [float(r.split(",")[1]) for r in rows]
    assert (
        fractions[0] == 0.0 and max(fractions[1:]) > 0.5
    )  # the first epoch resets plainly, later ones from the memory
    assert _no_ray_left()


def test_ray_shuts_down_when_the_run_fails(tmp_path, monkeypatch):
    recipe = trainer_module

    def fail(*args, **kwargs):
        raise RuntimeError("injected failure in the PPO update")

    monkeypatch.setattr(recipe, "ppo_update", fail)
    with pytest.raises(RuntimeError, match="injected failure"):
        recipe.main(
            [*TINY, "env=multiroom", "collector=ray", "num_collectors=2", "total_frames=128", f"output_dir={tmp_path}"]
        )
    assert _no_ray_left()
