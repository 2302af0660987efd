"""device=cuda: the learner on a GPU, the envs on CPU. These tests run wherever
torch sees a CUDA GPU (``pytest -m gpu`` selects them) and are skipped only
where it sees none."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_recipe import SMALL_NETS, TINY
from test_wiring import bfloat16_run_keeps_float32_results

from torchrl_adventurer.checkpoint import load_checkpoint
from torchrl_adventurer.config import parse_overrides
from torchrl_adventurer.trainers import AdventurerTrainer
from torchrl_adventurer.trainers import adventurer as trainer_module

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (torch sees none here)"),
]


def _tensors(*modules):
    for m in modules:
        yield from m.named_parameters()
        yield from m.named_buffers()


def test_every_learner_part_and_the_batch_live_on_the_gpu(tmp_path):
    """Policy, critic, estimator (its EMA copy and input normaliser), the
    episodic bonus's combination and the reward normaliser on cuda; the
    collected batch arrives there; one update gives finite logs and leaves
    every part there."""
    cfg = parse_overrides(
        [*TINY, SMALL_NETS, "env=multiroom", "novelty=bigan", "episodic=product", "device=cuda"]
        + ["eval_every=0", "total_frames=128", f"output_dir={tmp_path}"]
    )
    trainer = AdventurerTrainer(cfg)
    try:
        batch = next(iter(trainer.collector))
        assert batch.device.type == "cuda"
        logs = trainer.learn(batch)
        assert all(torch.isfinite(torch.tensor(v)) for v in logs.values()), logs
        parts = (trainer.actor, trainer.critic, trainer.novelty.estimator, trainer.reward_norm, trainer.combined)
        off = [name for name, t in _tensors(*parts) if t.device.type != "cuda"]
        assert not off, f"not on the GPU: {off}"
    finally:
        trainer.shutdown()


def test_bfloat16_compute_on_the_gpu_keeps_float32_results(tmp_path):
    """compute_dtype=bfloat16 with device=cuda: CUDA's autocast in the trunk and
    the estimator's steps (``test_wiring``'s check, on the GPU)."""
    bfloat16_run_keeps_float32_results(tmp_path, "cuda")


def test_a_gpu_run_checkpoints_evaluates_and_resumes(tmp_path):
    """Evaluation episodes (GPU policy, CPU env), a checkpoint that loads on
    the CPU with weights_only=True, and a resume that continues the frames."""
    args = [*TINY, SMALL_NETS, "env=multiroom", "novelty=rnd", "device=cuda", "eval_every=1"]
    out = trainer_module.main([*args, "total_frames=64", f"output_dir={tmp_path}"])
    ckpt = load_checkpoint(out / "checkpoint.pt")  # map_location cpu
    assert ckpt["counters"]["frames"] == 64
    assert all(t.device.type == "cpu" for t in ckpt["parts"]["actor"].values())
    assert (out / "csv" / "scalars" / "eval" / "episode_return.csv").is_file()
    out = trainer_module.main([*args, "total_frames=128", f"output_dir={tmp_path}", f"resume={out / 'checkpoint.pt'}"])
    assert load_checkpoint(out / "checkpoint.pt")["counters"]["frames"] == 128


def test_the_pipeline_benchmark_reports_its_table_on_the_gpu(tmp_path):
    out = tmp_path / "pipeline_cuda.json"
    cmd = [sys.executable, "benchmarks/pipeline.py", "--quick", "--env", "multiroom", "--no-scaling"]
    subprocess.run([*cmd, "--device", "cuda", "--json", str(out)], cwd=ROOT, check=True, timeout=600)
    res = json.loads(out.read_text())
    assert res["settings"]["set"] == ["device=cuda"]
    assert all(r["sps"] > 0 for r in res["methods"].values())
