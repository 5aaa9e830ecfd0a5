"""`sightlink-gs relay-map / relay-chain / relay-tree` as a user runs them (subprocesses)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers import assert_user_error, random_world, run_main, write_json
from planning.linkmodel import LinkModel
from planning.relaymap import CommunicationMap, make_grid
from planning.relaytree import relay_tree
from planning.loaders import load_world

# urban: 240 m × 180 m with buildings; (30, 160) is inside one
OP, UNIT, INSIDE = "10,10", "230,170", "30,160"


@pytest.fixture(scope="module")
def saved_map(tmp_path_factory):
    path = tmp_path_factory.mktemp("maps") / "urban.npz"
    proc = run_main("relay-map", "urban", "--operator", OP, "--relays", "3", "--grid", "15",
                   "--save", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    return path, json.loads(proc.stdout)


def test_relay_map_json(saved_map):
    path, out = saved_map
    assert path.exists()
    assert out["max_relays"] == 3 and out["grid"]["step"] == 15
    world = load_world("urban")
    assert out["grid"]["nodes"] == make_grid(world, 15).n
    assert set(out["shadow"]) == {"0", "1", "2", "3"}
    assert set(out["timing"]) >= {"build"}


@pytest.mark.parametrize("k", [0, 1, 3])
def test_chain_from_saved_map_equals_chain_built_on_the_spot(saved_map, k):
    path, _ = saved_map
    a = run_main("relay-chain", "--map", str(path), "--unit", UNIT, "--relays", str(k), "--json")
    b = run_main("relay-chain", "urban", "--operator", OP, "--grid", "15", "--unit", UNIT, "--relays", str(k), "--json")
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    assert a.stderr == "" and b.stderr == ""  # no progress text outside a terminal
    ja, jb = json.loads(a.stdout), json.loads(b.stdout)
    for key in ("cost", "feasible", "relays", "links", "link_costs", "relays_used", "grid"):
        assert ja[key] == jb[key], key
    # independent of the CLI: the library's own map
    world = load_world("urban")
    cmap = CommunicationMap.build(world, (10, 10), LinkModel(), make_grid(world, 15), k)
    chain = cmap.chain((230, 170), k)
    assert ja["feasible"] == chain.feasible
    if chain.feasible:
        assert np.isclose(ja["cost"], chain.cost)
        assert np.isclose(sum(ja["link_costs"]), ja["cost"])
        assert ja["relays_used"] == len(ja["relays"]) <= k
        assert len(ja["links"]) == ja["relays_used"] + 1
    else:
        assert ja["cost"] is None and "shadow" in ja["message"]


def test_infeasible_unit_is_reported_not_an_error(tmp_path):
    proc = run_main("relay-chain", "urban", "--operator", OP, "--unit", UNIT, "--relays", "1",
                   "--range", "60", "--grid", "20", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["feasible"] is False and out["cost"] is None and out["relays"] == [] and out["message"]
    text = run_main("relay-chain", "urban", "--operator", OP, "--unit", UNIT, "--relays", "1",
                   "--range", "60", "--grid", "20")
    assert text.returncode == 0 and "shadow" in text.stdout


def test_tree_cli_exact_and_enumerate_agree(tmp_path):
    args = ["relay-tree", "urban", "--operator", OP, "--unit", UNIT, "--unit", "200,20", "--relays", "2",
            "--grid", "30", "--json"]
    a = run_main(*args)
    b = run_main(*args, "--method", "enumerate")
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    ja, jb = json.loads(a.stdout), json.loads(b.stdout)
    assert ja["feasible"] and np.isclose(ja["cost"], jb["cost"])
    world = load_world("urban")
    t = relay_tree(world, (10, 10), [(230, 170), (200, 20)], LinkModel(), make_grid(world, 30).points, 2)
    assert np.isclose(ja["cost"], t.cost)
    assert ja["relays_used"] <= 2 and len(ja["links"]) == len(ja["link_costs"]) == ja["relays_used"] + 2


def test_plot_and_qgc_plan(tmp_path, saved_map):
    path, _ = saved_map
    png, plans = tmp_path / "chain.png", tmp_path / "plans"
    proc = run_main("relay-chain", "--map", str(path), "--unit", UNIT, "--relays", "3", "--json",
                   "--plot", str(png), "--qgc-plan", str(plans))
    assert proc.returncode == 0, proc.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = json.loads(proc.stdout)
    # one plan per relay, each ending at its own relay position (tests/test_qgc_plans.py flies them)
    assert len(out["qgc_plans"]) == out["relays_used"]
    world = load_world("urban")
    for entry, relay in zip(out["qgc_plans"], out["relays"]):
        doc = json.loads(Path(entry["file"]).read_text())
        assert doc["fileType"] == "Plan"
        last = doc["mission"]["items"][-1]["params"]
        np.testing.assert_allclose(world.from_geo(np.array([last[4:6]]))[0], relay, atol=1e-3)
    tree_png = tmp_path / "tree.png"
    proc = run_main("relay-tree", "urban", "--operator", OP, "--unit", UNIT, "--unit", "200,20",
                   "--relays", "2", "--grid", "30", "--plot", str(tree_png))
    assert proc.returncode == 0, proc.stderr
    assert tree_png.read_bytes()[:4] == b"\x89PNG"


def test_qgc_plan_needs_an_origin(tmp_path):
    world = random_world(40, n_obstacles=2)
    path = write_json(tmp_path / "w.geojson", world.to_geojson())
    proc = run_main("relay-chain", path, "--operator", "1,1", "--unit", "99,99", "--relays", "2",
                   "--grid", "20", "--model", "radio", "--qgc-plan", str(tmp_path / "x.plan"))
    assert_user_error(proc, "origin")


# ---------------------------------------------------------------------- bad input → exit 2
def test_operator_in_an_obstacle(tmp_path):
    assert_user_error(run_main("relay-map", "urban", "--operator", INSIDE, "--relays", "2",
                              "--save", str(tmp_path / "m.npz")), "operator", "obstacle")
    assert_user_error(run_main("relay-chain", "urban", "--operator", INSIDE, "--unit", UNIT, "--relays", "1"),
                      "operator")
    assert_user_error(run_main("relay-tree", "urban", "--operator", INSIDE, "--unit", UNIT, "--relays", "1"),
                      "operator")
    assert_user_error(run_main("relay-chain", "urban", "--operator", OP, "--unit", INSIDE, "--relays", "1"),
                      "unit")


def test_more_relays_than_the_saved_map(saved_map):
    path, _ = saved_map
    assert_user_error(run_main("relay-chain", "--map", str(path), "--unit", UNIT, "--relays", "4"),
                      "at most 3")


@pytest.mark.parametrize("step", ["0", "-5"])
def test_step_not_positive(tmp_path, step):
    assert_user_error(run_main("relay-map", "urban", "--operator", OP, "--relays", "1", f"--grid={step}",
                              "--save", str(tmp_path / "m.npz")), "--grid", "> 0")
    assert_user_error(run_main("relay-tree", "urban", "--operator", OP, "--unit", UNIT, "--relays", "1",
                              f"--grid={step}"), "--grid", "> 0")


def test_grid_too_large_without_force(tmp_path):
    # 0.35 m cells: about 353,000 cells, over 200,000 of them free
    assert_user_error(run_main("relay-map", "urban", "--operator", OP, "--relays", "1", "--grid", "0.35",
                              "--save", str(tmp_path / "m.npz")), "200,000", "--force")
    assert_user_error(run_main("relay-chain", "urban", "--operator", OP, "--unit", UNIT, "--relays", "1",
                              "--grid", "0.01"), "memory", "--max-memory")
    assert_user_error(run_main("relay-map", "urban", "--operator", OP, "--relays", "1000000000",
                              "--save", str(tmp_path / "m.npz")), "--relays")
    assert_user_error(run_main("relay-map", "urban", "--operator", OP, "--relays", "500", "--max-memory", "0.001",
                              "--save", str(tmp_path / "m.npz")), "memory", "--max-memory")


def test_damaged_or_foreign_map(tmp_path, saved_map):
    path, _ = saved_map
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:200])
    assert_user_error(run_main("relay-chain", "--map", str(bad), "--unit", UNIT, "--relays", "1"), "map")
    assert_user_error(run_main("relay-chain", "--map", str(tmp_path / "none.npz"), "--unit", UNIT,
                              "--relays", "1"), "map")
    assert_user_error(run_main("relay-chain", "field", "--map", str(path), "--unit", "5,5", "--relays", "1"),
                      "built for world")
    assert_user_error(run_main("relay-chain", "--map", str(path), "--unit", UNIT, "--relays", "1",
                              "--model", "radio"), "--model")
    assert_user_error(run_main("relay-chain", "--map", str(path), "--operator", "20,10", "--unit", UNIT,
                              "--relays", "1"), "operator")


def test_other_bad_input(tmp_path):
    assert_user_error(run_main("relay-chain", "urban", "--unit", UNIT, "--relays", "1"), "--operator")
    assert run_main("relay-chain", "urban", "--operator", OP, "--unit", "nan,3", "--relays", "1").returncode == 2
    assert run_main("relay-tree", "urban", "--operator", OP, "--unit", UNIT, "--relays", "-1").returncode == 2
    assert_user_error(run_main("relay-tree", "urban", "--operator", OP, "--unit", UNIT, "--relays", "3",
                              "--grid", "5", "--method", "enumerate"), "enumerate")


def test_progress_only_on_a_terminal(tmp_path):
    """stderr on a pseudo-terminal gets progress; stdout keeps pure JSON."""
    import os
    import pty
    import subprocess
    import sys

    master, slave = pty.openpty()
    try:
        proc = subprocess.run([sys.executable, "-m", "groundstation.cli", "relay-map", "urban", "--operator", OP,
                               "--relays", "2", "--grid", "10", "--save", str(tmp_path / "m.npz"), "--json"],
                              stdout=subprocess.PIPE, stderr=slave, timeout=120)
        os.close(slave)
        slave = -1
        chunks = []
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:
                break
            if not data:
                break
            chunks.append(data)
    finally:
        if slave >= 0:
            os.close(slave)
        os.close(master)
    assert proc.returncode == 0
    json.loads(proc.stdout)  # untouched by progress
    err = b"".join(chunks).decode(errors="replace")
    assert "link costs" in err and "%" in err
