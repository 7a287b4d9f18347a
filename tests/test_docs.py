"""The README shows what the project really has: the Python example is the one the client tests
run, and the two opening commands are the scripts CI runs."""

from __future__ import annotations

import re

from cli_support import ROOT


def test_readme_python_example_is_the_tested_quickstart() -> None:
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    quickstart = (ROOT / "clients" / "python" / "examples" / "quickstart.py").read_text()
    assert blocks and blocks[0].strip() == quickstart.strip()


def test_readme_opens_with_the_two_commands_ci_runs() -> None:
    readme = (ROOT / "README.md").read_text()
    first = re.search(r"```bash\n(.*?)```", readme, re.S)
    assert first
    commands = [line.split("#")[0].strip() for line in first.group(1).splitlines() if line.strip()]
    assert commands == ["./scripts/train.sh", "./scripts/test.sh"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "./scripts/test.sh" in ci
    train = (ROOT / "scripts" / "train.sh").read_text()
    assert "--task dmc/cheetah_run" in train and "scripts/setup.sh" in train
