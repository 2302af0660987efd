"""Long runs survive faults: kill -9 then resume, SIGTERM / SIGINT write a
checkpoint and exit 0, and checkpoint writes that fail keep the previous one.
The runs are real recipe subprocesses on MiniGrid."""

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_adventurer import checkpoint as ckpt_mod
from torchrl_adventurer.checkpoint import Checkpointer, CheckpointError, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
BATCH = 2 * 32
ARGS = [
    "env=multiroom",
    "num_envs=2",
    "rollout_steps=32",
    "num_minibatches=2",
    "ppo_epochs=1",
    "novelty_minibatches=2",
    "obs_norm_warmup=16",
    "progress=false",
    "pictures=false",
    "eval_every=0",
    "checkpoint_every=1",
    "novelty=rnd",
    'novelty_kwargs={"latent_dim": 8, "hidden": 32, "channels": [8, 8, 8]}',
]


def _start(out: Path, total: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "recipes/ppo_adventurer.py", *ARGS, f"total_frames={total}", f"output_dir={out}", *extra],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_checkpoint(proc: subprocess.Popen, path: Path, timeout: float = 300.0) -> None:
    t0 = time.monotonic()
    while not path.is_file():
        assert proc.poll() is None, f"the run ended before its first checkpoint:\n{proc.stderr.read()[-2000:]}"
        assert time.monotonic() - t0 < timeout, "no checkpoint in time"
        time.sleep(0.2)


def _logged_steps(out: Path) -> list[int]:
    return [
        int(float(r.split(",")[0])) for r in (out / "csv" / "scalars" / "time" / "sps.csv").read_text().splitlines()
    ]


def _resume_and_finish(out: Path, total: int) -> None:
    done = subprocess.run(
        [
            sys.executable,
            "recipes/ppo_adventurer.py",
            *ARGS,
            f"total_frames={total}",
            f"output_dir={out}",
            f"resume={out / 'checkpoint.pt'}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert load_checkpoint(out / "checkpoint.pt")["counters"]["frames"] == total  # loads with weights_only=True
    assert _logged_steps(out) == list(range(BATCH, total + 1, BATCH))  # continuous: every batch once, none twice


def test_kill_9_then_resume_continues_without_duplicate_steps(tmp_path):
    total = 40 * BATCH
    proc = _start(tmp_path, total)
    _wait_for_checkpoint(proc, tmp_path / "checkpoint.pt")
    proc.kill()  # SIGKILL: no handler runs
    proc.communicate()  # waits, and closes its pipes
    saved = load_checkpoint(tmp_path / "checkpoint.pt")["counters"]["frames"]
    assert 0 < saved < total
    _resume_and_finish(tmp_path, total)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_checkpoints_at_the_batch_boundary_and_exits_0(tmp_path, sig):
    total = 200 * BATCH
    proc = _start(tmp_path, total, "pictures=true")
    _wait_for_checkpoint(proc, tmp_path / "checkpoint.pt")
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    assert f"{sig.name}: stopped at" in err
    frames = load_checkpoint(tmp_path / "checkpoint.pt")["counters"]["frames"]
    assert frames < total and _logged_steps(tmp_path)[-1] == frames  # nothing logged past the checkpoint
    assert (tmp_path / "curves.png").is_file()
    if sig == signal.SIGTERM:
        _resume_and_finish(tmp_path, frames + 2 * BATCH)


def test_an_unwritable_output_dir_is_refused_at_once(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    run = subprocess.run(
        [sys.executable, "recipes/ppo_adventurer.py", *ARGS, "total_frames=64", f"output_dir={blocker / 'run'}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert run.returncode != 0
    assert f"output_dir={blocker / 'run'} is not writable" in run.stderr


def test_a_full_disk_at_checkpoint_time_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    net = torch.nn.Linear(2, 2)
    path = tmp_path / "checkpoint.pt"
    ckpt = Checkpointer(path, {"net": net}, run={"env": "multiroom"})
    ckpt.save(frames=64)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt_mod.torch, "save", full)
    with pytest.raises(CheckpointError, match="the disk is full .*the previous checkpoint there is kept"):
        ckpt.save(frames=128)
    monkeypatch.undo()
    assert load_checkpoint(path)["counters"]["frames"] == 64 and not path.with_suffix(".pt.tmp").exists()


def test_a_second_ctrl_c_interrupts_at_once_and_handlers_come_back():
    from torchrl_adventurer.checkpoint import StopSignals

    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with StopSignals() as stop:
            os.kill(os.getpid(), signal.SIGINT)
            assert stop.requested == "SIGINT"  # the first asks for a stop at the next batch boundary
            os.kill(os.getpid(), signal.SIGINT)  # the second does not wait
    assert signal.getsignal(signal.SIGINT) is before


def test_the_resettable_memory_is_checkpointed_and_resumed(tmp_path):
    """Both epochs of the memory go into the checkpoint (loading with
    weights_only=True), and a resumed run's first episodes start from it."""
    from torchrl_adventurer.trainers import adventurer as trainer_module

    recipe = trainer_module
    args = [
        *ARGS,
        "env=fetch_pick_and_place",
        "resettable=true",
        "memory_size=4",
        "max_episode_steps=10",
        "rollout_steps=16",
        f"output_dir={tmp_path}",
    ]
    recipe.main([*args, "total_frames=64"])
    memory = load_checkpoint(tmp_path / "checkpoint.pt")["parts"]["memory"]
    assert len(memory["previous"]) == 4 and memory["epochs"] == 2
    assert all(isinstance(st, torch.Tensor) and st.dtype == torch.uint8 for _, st in memory["previous"])
    recipe.main([*args, "total_frames=128", f"resume={tmp_path / 'checkpoint.pt'}"])
    rows = (tmp_path / "csv" / "scalars" / "train" / "episodes_from_memory.csv").read_text().splitlines()
    fractions = {int(float(r.split(",")[0])): float(r.split(",")[1]) for r in rows}
    # 10-step episodes, 16-step epochs: in a run's second batch, the episodes that began in its first epoch began from
    # the memory only if the previous epoch's memory was there, that is, only in the resumed run
    assert fractions[64] == 0.5 and fractions[128] == 1.0
