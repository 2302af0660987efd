"""The README's composition example runs, on one env, a SerialEnv and a ParallelEnv."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs_on_a_plain_gym_env_a_serial_env_and_a_parallel_env():
    text = README.read_text()
    block = re.search(r"<!-- readme-example.*?-->\s*```python\n(.*?)```", text, re.S).group(1)
    runs = re.findall(r"^batch, losses, logs, memory = explore\((.*)\)", block, re.M)
    assert [r.split("(")[0] for r in runs] == ["montezuma", "SerialEnv", "ParallelEnv"]
    seen = []
    scope: dict = {"__name__": "readme_example"}
    defs, _, calls = block.partition("\n\nbatch, losses, logs, memory = explore(montezuma())")
    exec(compile(defs, "README.md", "exec"), scope)
    explore = scope["explore"]

    def recording(base, **kw):
        out = explore(base, **kw)
        seen.append(out)
        return out

    scope["explore"] = recording
    exec(compile("batch, losses, logs, memory = explore(montezuma())" + calls, "README.md", "exec"), scope)
    assert len(seen) == 3
    for (batch, losses, logs, memory), n in zip(seen, (1, 2, 2)):
        assert batch.shape == (n, 32)
        assert batch["next", "intrinsic_reward"].shape == batch["next", "reward"].shape
        assert all(torch.isfinite(losses[k]) for k in ("loss_objective", "loss_critic", "loss_entropy"))
        assert "loss_discriminator" in logs
        assert memory.previous_size > 0  # the memory filled from the envs' states, through EnvSnapshot
        assert "env_state" not in batch.keys(True) and ("next", "env_state") not in batch.keys(True)  # not stored
        assert batch["pixels"].shape[-3:] == (4, 84, 84) and batch["pixels"].dtype == torch.float32
