"""The import layers of DESIGN.md hold: the contract in pyproject.toml, checked by import-linter."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_layers_hold():
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.exists():
        exe = shutil.which("lint-imports")
    if not exe:
        pytest.skip("import-linter is not installed")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([str(exe), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "3 kept, 0 broken" in proc.stdout  # the layers, inside planning, inside comms


def test_planning_reads_nothing_of_ours_at_import():
    """A cheaper second check that needs no tool: importing every planning module pulls in no
    other package of ours."""
    code = ("import importlib, pkgutil, sys, planning\n"
            "for m in pkgutil.walk_packages(planning.__path__, 'planning.'):\n"
            "    importlib.import_module(m.name)\n"
            "ours = {'comms', 'rover', 'unit', 'groundstation', 'sim'}\n"
            "print(sorted(n for n in sys.modules if n.split('.')[0] in ours))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]", out.stdout
