import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs():
    text = README.read_text()
    block = re.search(r"<!-- readme-example.*?-->\s*```python\n(.*?)```", text, re.S).group(1)
    scope: dict = {}
    exec(compile(block, "README.md", "exec"), scope)
    batch, logs = scope["batch"], scope["logs"]
    assert batch["advantage"].shape == batch["next", "reward"].shape
    assert int(scope["env"].transform[1].count) == 256  # statistics folded once per batch of 64
    assert "loss_discriminator" in logs
