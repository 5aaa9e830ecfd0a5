"""`sightlink-gs safety`: plans, full runs, select, bad input, local and dask runs alike."""

import contextlib
import io
import json
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass

import pytest

from groundstation.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass
class Run:
    returncode: int
    stdout: str
    stderr: str


def gs(*args, check=True):
    """`sightlink-gs safety ARGS` in this process (start-up costs seconds on a busy machine)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(["safety", *args])
        except SystemExit as exc:  # argparse
            code = exc.code
    p = Run(code, out.getvalue(), err.getvalue())
    if check:
        assert p.returncode == 0, p.stderr
    return p


def test_real_command_exit_status(tmp_path):
    f = tmp_path / "cyclic.toml"
    f.write_text(BASE.format(parents_a='["B"]', load="[10, 10]", goal="[55, 20]"))
    env = dict(os.environ, PYTHONPATH=ROOT)
    p = subprocess.run([sys.executable, "-m", "groundstation.cli", "safety", str(f), "--plans"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "cycle: A -> B -> A" in p.stderr


def test_plans_listed_and_counted():
    out = json.loads(gs("two_buildings", "--plans", "--json").stdout)
    assert out["count"] == 6 and out["listed"] == 6
    assert out["plans"][0]["order"] == ["EX1", "EX2", "CP1", "CP2"]
    assert out["plans"][0]["queues"] == [["EX1", "EX2"], ["CP1", "CP2"]]
    out = json.loads(gs("two_buildings", "--plans", "--limit", "2", "--json").stdout)
    assert out["count"] == 6 and len(out["plans"]) == 2


def test_select_csv(tmp_path):
    rows = ["plan,cost,risk,duration", "p11,2250,1525,11", "p12,2100,1745,6", "p13,2100,1429,10",
            "p14,2150,1605,8", "p21,2300,1721,9", "p22,2350,2076,5", "p23,2100,1553,8", "p24,2150,1830,7",
            "p31,2500,1300,14", "p32,2450,1592,7", "p33,2200,1348,12", "p34,2300,1466,10"]
    f = tmp_path / "plans.csv"
    f.write_text("\n".join(rows) + "\n")
    out = json.loads(gs("select", str(f), "--json").stdout)
    assert {"selected", "phi", "non_dominated", "candidates", "plans"} <= set(out)
    assert out["selected"] == "p13"
    assert out["candidates"] == ["p13", "p31", "p33"]
    p11 = out["plans"][0]
    assert {"normalised", "dominated_by", "distance"} <= set(p11)
    assert p11["dominated_by"] == ["p13"]
    assert p11["normalised"]["duration"] == pytest.approx(2.2)
    text = gs("select", str(f)).stdout
    assert "selected: p13" in text


@pytest.mark.parametrize("rows, message", [
    (["plan,cost,risk"], "header must be"),
    (["plan,cost,risk,duration", "a,1,x,3"], "line 2: risk 'x' is not a number"),
    (["plan,cost,risk,duration", "a,1,nan,3"], "line 2: risk must be a finite number"),
])
def test_select_bad_csv(tmp_path, rows, message):
    f = tmp_path / "bad.csv"
    f.write_text("\n".join(rows) + "\n")
    p = gs("select", str(f), check=False)
    assert p.returncode == 2
    assert message in p.stderr and len(p.stderr.strip().splitlines()) == 1


BASE = """
[site]
boundary = [[0, 0], [60, 0], [60, 40], [0, 40]]
[[obstacles]]
name = "cabin"
polygon = [[20, 15], [30, 15], [30, 25], [20, 25]]
[[activities]]
name = "A"
parents = {parents_a}
amount = 10
  [[activities.equipment]]
  type = "truck"
  load = {load}
  dump = [50, 10]
[[activities]]
name = "B"
parents = ["A"]
amount = 10
  [[activities.equipment]]
  type = "truck"
  load = [10, 30]
  dump = [50, 30]
[[workers]]
name = "ann"
activity = "A"
start = [5, 20]
goal = {goal}
"""


@pytest.mark.parametrize("fields, message", [
    (dict(parents_a='["B"]', load="[10, 10]", goal="[55, 20]"), "cycle: "),
    (dict(parents_a="[]", load="[25, 20]", goal="[55, 20]"), "activity 'A' equipment 1 (truck): load place (25, 20) lies inside obstacle 'cabin'"),
    (dict(parents_a="[]", load="[10, 10]", goal="[25, 20]"), "worker 'ann': goal (25, 20) lies inside obstacle 'cabin'"),
    (dict(parents_a='["C"]', load="[10, 10]", goal="[55, 20]"), "activity 'A': parent 'C' is not an activity"),
])
def test_bad_scenarios_name_the_item(tmp_path, fields, message):
    f = tmp_path / "bad.toml"
    f.write_text(BASE.format(**fields))
    p = gs(str(f), "--plans", check=False)
    assert p.returncode == 2, p.stdout
    assert message in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_unreachable_goal(tmp_path):
    # the goal sits in a walled-off corner of the site
    text = BASE.format(parents_a="[]", load="[10, 10]", goal="[57, 37]") + textwrap.dedent("""
        [[obstacles]]
        name = "fence"
        polygon = [[52, 32], [60, 32], [60, 33], [53, 33], [53, 40], [52, 40]]
        """)
    f = tmp_path / "fenced.toml"
    f.write_text(text)
    p = gs(str(f), "--plans", check=False)
    assert p.returncode == 2
    assert "worker 'ann'" in p.stderr and "cannot be reached" in p.stderr


def test_broken_toml(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[site\nboundary = 3")
    p = gs(str(f), "--plans", check=False)
    assert p.returncode == 2 and "not valid TOML" in p.stderr


@pytest.mark.slow
def test_full_run_json_and_report(tmp_path):
    out = json.loads(gs("depot", "--variants", "--json", "--report", str(tmp_path / "rep")).stdout)
    assert out["orders"] == 2 and out["variants"] == ["original", "resources", "space", "speed"]
    assert len(out["plans"]) == 8 and all(p["feasible"] for p in out["plans"])
    names = [p["plan"] for p in out["plans"]]
    assert out["selection"]["selected"] in names
    speed = next(p for p in out["plans"] if p["plan"] == "P1-speed")
    orig = next(p for p in out["plans"] if p["plan"] == "P1")
    assert speed["duration"] < orig["duration"]
    p2 = next(p for p in out["plans"] if p["plan"] == "P2")  # found+road vs road+found: one queue
    assert p2["same_as"] == "P1" and orig["same_as"] is None
    assert speed["risk"] == pytest.approx(orig["risk"] + 0.01 * 1.5**4)  # the speed-risk relation
    html = (tmp_path / "rep" / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 2 and "Table 4.1" in html


@pytest.mark.slow
def test_dask_and_local_runs_give_the_same_table(tmp_path):
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster:
        dask = json.loads(gs("depot", "--variants", "--json", "--scheduler", cluster.scheduler_address).stdout)
    local = json.loads(gs("depot", "--variants", "--json", "--workers", "2").stdout)
    one = json.loads(gs("depot", "--variants", "--json").stdout)
    assert dask["plans"] == local["plans"] == one["plans"]
    assert dask["selection"] == local["selection"] == one["selection"]
