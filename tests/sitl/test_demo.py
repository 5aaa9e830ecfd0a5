"""`sightlink-sim demo`, the README's main job: real simulators, daemons and Zenoh on loopback."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import assert_user_error, ref_visible, run_cli
from planning.loaders import load_world


@pytest.mark.slow
def test_demo_mission_builds_a_chain_that_holds(tmp_path):
    picture = tmp_path / "demo.png"
    proc = run_cli("demo", "--json", "--speedup", "10", "--plot", str(picture), prog="sim.cli", timeout=240)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-2000:])
    report = json.loads(proc.stdout)
    assert report["success"] and report["all_arrived"]
    world = load_world(report["world"])
    relays = report["relays"]
    assert len(relays) == 3
    for r in relays:
        assert r["status"] == "arrived"
        assert np.hypot(r["final"][0] - r["target"][0], r["final"][1] - r["target"][1]) <= 1.5
        assert r["final"] != r["start"]
    # every link of operator → relays → unit holds at the final positions (independent check)
    chain = [report["operator"], *[r["final"] for r in relays], report["unit"]]
    for a, b in zip(chain[:-1], chain[1:]):
        assert ref_visible(world, a, b, sight_range=60.0), (a, b)
    assert len(report["link_costs"]) == 4 and all(np.isfinite(report["link_costs"]))
    assert picture.stat().st_size > 10_000


def test_demo_rejects_bad_input():
    assert_user_error(run_cli("demo", "--unit", "30,30", prog="sim.cli"), "inside an obstacle")
    assert_user_error(run_cli("demo", "--relays", "4", prog="sim.cli"), "--parked")
