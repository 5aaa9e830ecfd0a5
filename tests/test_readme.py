"""The README's Python API example runs and prints what it promises."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_api_example_runs():
    blocks = _python_blocks()
    assert blocks, "README has no Python example"
    code = blocks[0]
    assert len(code.strip().splitlines()) <= 12
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), {})
    first, second = out.getvalue().splitlines()
    feasible, used, cost = first.split()
    assert feasible == "True" and 0 <= int(used) <= 3 and float(cost) > 0
    assert second in ("True", "False")


def test_ci_runs_the_readme_test_command_verbatim():
    commands = [line for line in README.read_text().splitlines() if line.startswith("apt-get update")]
    assert len(commands) == 2, commands
    ci = (README.parent / ".ci" / "run").read_text().splitlines()
    assert commands[1] in ci
