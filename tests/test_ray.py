"""collector=ray on a local Ray instance: TorchRL's RayCollector, learner-side novelty scoring."""

import functools
import subprocess

import pytest
import torch

ray = pytest.importorskip("ray")

from torchrl_adventurer import load_recipe  # noqa: E402
from torchrl_adventurer.checkpoint import load_checkpoint  # noqa: E402
from torchrl_adventurer.collection import make_collector, make_novelty, make_worker_env  # noqa: E402
from torchrl_adventurer.envs.factory import make_env, task_spec  # noqa: E402
from torchrl_adventurer.models import make_models  # noqa: E402


def _no_ray_left() -> bool:
    return not ray.is_initialized() and subprocess.run(["pgrep", "-f", "raylet"], capture_output=True).returncode != 0


def test_ray_collectors_use_the_latest_policy_and_the_learner_scores_the_batch():
    env = make_env("multiroom")
    actor = make_models(env.observation_spec, env.action_spec, image_key="pixels").actor
    novelty = make_novelty("rnd", env.observation_spec, task_spec("multiroom"), latent_dim=8, hidden=8, channels=(8, 8, 8))
    env_fn = functools.partial(make_worker_env, name="multiroom", num_envs=2, vector=True)
    collector = make_collector(env_fn, actor, frames_per_batch=256, total_frames=768, ray_collectors=2)
    try:
        for batch in collector:
            assert batch.shape == (4, 64)  # two collectors of two envs, laid out [num_envs, T]
            with torch.no_grad():
                log_prob = actor.get_dist(batch.exclude("action_log_prob").clone()).log_prob(batch["action"])
            torch.testing.assert_close(batch["action_log_prob"], log_prob, rtol=1e-4, atol=1e-4)  # the latest weights
            scored = novelty(batch)  # learner-side: the batch as the single-process recipe scores it
            torch.testing.assert_close(scored["next", "novelty"].reshape(-1), novelty.estimator.score(novelty.visited_states(batch)))
            with torch.no_grad():
                for p in actor.parameters():
                    p.add_(0.05 * torch.randn_like(p))
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    assert _no_ray_left()


def test_recipe_with_collector_ray_leaves_checkpoint_metrics_and_curves(tmp_path):
    out = load_recipe().main(["env=multiroom", "collector=ray", "num_collectors=2", "num_envs=2", "rollout_steps=32", "num_minibatches=2",
                              "ppo_epochs=1", "novelty_minibatches=2", "obs_norm_warmup=16", "total_frames=128", "progress=false",
                              "eval_every=0", f"output_dir={tmp_path}", 'novelty_kwargs={"latent_dim": 8, "hidden": 32, "channels": [8, 8, 8]}'])
    assert load_checkpoint(out / "checkpoint.pt")["counters"]["frames"] == 128
    rows = (out / "csv" / "scalars" / "novelty" / "mean.csv").read_text().splitlines()
    assert len(rows) == 2 and (out / "curves.png").is_file()
    assert _no_ray_left()
