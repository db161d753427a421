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


def test_readme_links_to_docs_that_exist():
    readme = open(os.path.join(ROOT, "README.md")).read()
    links = set(re.findall(r"\]\((docs/[^)]+)\)", readme))
    assert links, "the README links to docs/"
    for link in links:
        assert os.path.exists(os.path.join(ROOT, link)), link


def test_readme_command_lines_parse():
    """Every `nuc-warp ...` line of the README's command-line block uses options
    the CLI has (a renamed or removed option fails here)."""
    import shlex

    from nuc_warp.cli import build_parser, check_method_options

    readme = open(os.path.join(ROOT, "README.md")).read()
    block = re.search(r"## Command line.*?```bash\n(.*?)```", readme, re.S).group(1)
    commands = [line.split("#")[0].strip() for line in block.splitlines() if line.startswith("nuc-warp ")]
    assert len(commands) >= 8
    for command in commands:
        args = build_parser().parse_args(shlex.split(command)[1:])
        if args.command == "correct":  # and none gives an option its method would refuse
            check_method_options(args)
