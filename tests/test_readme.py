"""The README's quick start is what CI runs."""

import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_ci_runs_the_readme_quick_start():
    readme = open(os.path.join(ROOT, "README.md")).read()
    block = re.search(r"## Quick start.*?```bash\n(.*?)```", readme, re.S).group(1)
    commands = [line for line in block.splitlines() if line.strip()]
    assert len(commands) == 2
    ci = open(os.path.join(ROOT, ".ci", "run")).read().splitlines()
    for command in commands:
        assert command in ci, f"README command not in .ci/run: {command}"
