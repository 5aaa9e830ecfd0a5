"""A few real processes of the command lines, as a user starts them (the rest run in-process)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from helpers import run_cli


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys; print(' '.join(sorted(sys.modules)))"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


def test_help_lists_every_command_and_imports_none():
    proc = run_cli("--help")
    assert proc.returncode == 0
    from groundstation.cli import COMMANDS

    for name in COMMANDS:
        assert name in proc.stdout
    mods = _modules_after("from groundstation.cli import build_parser\nbuild_parser(argv=['--help'])")
    assert not {"numpy", "shapely", "scipy", "networkx", "zenoh"} & mods
    assert not any(m.startswith("groundstation.cmd_") for m in mods)


@pytest.mark.parametrize("command, heavy", [
    ("relay-chain", {"scipy", "networkx", "zenoh", "planning.motion", "matplotlib"}),
    ("check", {"zenoh", "planning.motion", "matplotlib", "networkx"}),
    ("fleet", {"shapely", "scipy", "networkx", "planning.motion"}),
])
def test_a_command_imports_only_its_own_module(command, heavy):
    mods = _modules_after(f"from groundstation.cli import build_parser\nbuild_parser(argv=[{command!r}])")
    assert not heavy & mods, heavy & mods


def test_map_then_chain_in_real_processes(tmp_path):
    path = tmp_path / "m.npz"
    made = run_cli("relay-map", "urban", "--operator", "10,10", "--relays", "3", "--grid", "15",
                   "--save", str(path), "--json")
    assert made.returncode == 0, made.stderr
    chain = run_cli("relay-chain", "--map", str(path), "--unit", "150,100", "--relays", "3", "--json")
    assert chain.returncode == 0, chain.stderr
    out = json.loads(chain.stdout)
    assert out["feasible"] and out["relays_used"] <= 3


def test_sim_help_and_a_usage_error():
    assert "vehicle" in run_cli("--help", prog="sim.cli").stdout
    bad = run_cli("demo", "--relays", "x", prog="sim.cli")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
