"""A mission judged by its outcome (`sim.mission.outcomes`, `sim.mission.report`): pure functions
over traces built here by hand, on a square with one wall, so every line of sight is known.

The world: a 100 m square, a wall x 45..55 from y 0 to 60; range 45 m. Rover 1 stands at
(20, 65); rover 2 starts at (20, 30), 35 m below it (linked). Unit 33 stands behind the wall at
(80, 30): nobody sees it. From (58, 66), above the wall's end, rover 2 sees unit 33 and rover 1.
Each geometric fact the tests rely on is checked first with Algorithm 3 (`check_network`).
"""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
from shapely.geometry import Polygon, box

from planning.network import check_network
from planning.world import World
from sim.mission import outcomes
from sim.mission.report import MissionReport, network_verdict, table
from sim.mission.truth import truth_timeline

WALLED = World.from_polygons(Polygon([(0, 0), (100, 0), (100, 100), (0, 100)]), [box(45, 0, 55, 60)])
RANGE = 45.0
ROVER1, START, ARRIVE, ASIDE = (20.0, 65.0), (20.0, 30.0), (58.0, 66.0), (30.0, 40.0)
HIDDEN = (80.0, 30.0)           # unit 33, behind the wall
NEAR_START = (25.0, 5.0)        # a unit only rover 2 at its start sees
NEAR_ROVER1 = (25.0, 75.0)      # a unit rover 1 sees
UNITS = (33, 34)
T = np.arange(0.0, 20.0 + 1e-9, 0.5)
needs_gpsfake = pytest.mark.skipif(shutil.which("gpsfake") is None, reason="gpsfake not installed (gpsd-clients)")


def seen(q, r) -> list[bool]:
    check = check_network(WALLED, np.array(q), np.array(r), sight_range=RANGE)
    return [j not in check.disconnected_units for j in range(len(r))]


def test_the_geometry_is_what_the_tests_say():
    assert seen([ROVER1, START], [HIDDEN, NEAR_START]) == [False, True]
    assert seen([ROVER1, ARRIVE], [HIDDEN, NEAR_START]) == [True, False]
    assert seen([ROVER1, ARRIVE], [HIDDEN, NEAR_ROVER1]) == [True, True]
    assert seen([ROVER1, ASIDE], [HIDDEN, NEAR_START]) == [False, True]
    for q in ([ROVER1, START], [ROVER1, ARRIVE], [ROVER1, ASIDE]):
        assert check_network(WALLED, np.array(q), np.zeros((0, 2)), sight_range=RANGE).relay_connected


def scenario(end_at, other_unit, drive=(4.0, 8.0)):
    """Rover 2 stands at START until drive[1], then at `end_at` (the path between, around the
    wall, matters not: only where it ends is judged); the units stand."""
    q = np.zeros((len(T), 2, 2))
    q[:, 0] = ROVER1
    q[:, 1] = np.where((T < drive[1])[:, None], np.array(START), np.array(end_at))
    r = np.zeros((len(T), 2, 2))
    r[:, 0], r[:, 1] = HIDDEN, other_unit
    truth = truth_timeline(WALLED, T, q, r, UNITS, RANGE)
    return truth, q, r


def judge(end_at, other_unit, outcome="arrived"):
    truth, q, r = scenario(end_at, other_unit)
    return outcomes.judge_drives(WALLED, truth, q, r, (1, 2), UNITS, [(2, 33, 4.0, 8.0, outcome)], RANGE)


def test_a_drive_that_arrives_while_its_unit_stays_out_of_sight_is_no_success():
    drives = judge(ASIDE, NEAR_ROVER1)
    assert [d.outcome for d in drives] == ["arrived"]  # the drive did arrive ...
    assert sum(d.succeeded for d in drives) == 0       # ... and repaired nothing
    assert drives[0].back_in_sight is None
    assert outcomes.drive_outcomes(drives) == {"arrived": 1}


def test_a_drive_that_brings_its_unit_back_in_sight_at_no_cost_succeeds():
    (drive,) = judge(ARRIVE, NEAR_ROVER1)
    assert drive.succeeded and drive.cost == () and 8.0 <= drive.back_in_sight <= 8.0 + outcomes.SETTLE_S


def test_a_drive_that_loses_another_unit_is_no_success():
    (drive,) = judge(ARRIVE, NEAR_START)
    assert drive.back_in_sight is not None and not drive.succeeded
    assert drive.cost == ("unit 34",)


def test_a_unit_back_only_after_the_settle_time_is_no_success():
    truth, q, r = scenario(ARRIVE, NEAR_ROVER1, drive=(4.0, 14.0))  # in sight 6 s after the drive's end
    (drive,) = outcomes.judge_drives(WALLED, truth, q, r, (1, 2), UNITS, [(2, 33, 4.0, 8.0, "arrived")], RANGE)
    assert not drive.succeeded


def test_episodes_name_their_cause_detection_decision_drive_and_restoration():
    truth, q, r = scenario(ARRIVE, NEAR_ROVER1)
    reports = [(0.2, 1, False), (1.0, 2, False), (12.0, 1, True)]
    decisions = [(2.0, 1, {"kind": "awarded", "winner": 2, "unit": 33, "event": [1, 5]}),
                 (8.0, 2, {"kind": "move", "winner": 2, "unit": 33, "event": [1, 5], "outcome": "arrived"})]
    runs = outcomes.order_runs([(3.0, 2, 0), (4.0, 2, 77), (6.0, 2, 77), (8.0, 2, 0), (9.0, 1, 0)])
    assert runs == {2: [(4.0, 8.0)]}
    rows = outcomes.drives_from(decisions, runs)
    assert rows == [(2, 33, 4.0, 8.0, "arrived")]
    drives = outcomes.judge_drives(WALLED, truth, q, r, (1, 2), UNITS, rows, RANGE)
    (ep,) = outcomes.disconnection_episodes(WALLED, truth, q, (1, 2), reports, decisions, [], drives, RANGE)
    assert ep.start == 0.0 and ep.lost_units == (33,) and ep.lost_vehicles == ()
    assert ep.detected == 0.2 and ep.decision == "auction: rover 2 for unit 33"
    assert (ep.drive_start, ep.drive_end) == (4.0, 8.0)
    first_valid = float(T[np.flatnonzero(truth.valid)[0]])
    assert ep.end == first_valid and ep.valid_after_drive == max(first_valid, 8.0)


def test_a_vehicle_cut_off_is_named():
    q = np.zeros((len(T), 2, 2))
    q[:, 0], q[:, 1] = ROVER1, (80.0, 10.0)  # behind the wall from rover 1
    r = np.zeros((len(T), 0, 2))
    truth = truth_timeline(WALLED, T, q, r, (), RANGE)
    (ep,) = outcomes.disconnection_episodes(WALLED, truth, q, (1, 2), [], [], [], [], RANGE)
    assert ep.end is None and ep.lost_units == () and len(ep.lost_vehicles) == 1 and ep.decision == "none"


def test_bound_against_a_brute_force_reading():
    """Where the units stand, a valid placement exists or not; the bound is the share of instants."""
    r = np.zeros((len(T), 1, 2))
    r[:, 0] = HIDDEN
    assert outcomes.bound(WALLED, T, r, 2, RANGE) == 1.0   # one unit: a vehicle beside it, a spare beside that
    r2 = np.zeros((len(T), 2, 2))
    r2[:, 0], r2[:, 1] = (5.0, 5.0), (95.0, 5.0)        # 90 m apart, the wall between: two vehicles too few
    assert seen([(5.0, 30.0), (95.0, 30.0)], [(5.0, 5.0), (95.0, 5.0)]) == [True, True]
    assert not check_network(WALLED, np.array([(5.0, 30.0), (95.0, 30.0)]), np.zeros((0, 2)), sight_range=RANGE).valid
    assert outcomes.bound(WALLED, T, r2, 2, RANGE) == 0.0


def report(valid, required=None, daemons_ok=True) -> MissionReport:
    v = np.asarray(valid, bool)
    return MissionReport(
        world="walled", seed=1, duration_s=10.0, vehicles=2, units=1, transport="zenoh", sensing="geometry",
        policy="local", range=RANGE, valid_fraction=float(v.mean()), bound=1.0, network=network_verdict(v),
        protocol_agreement=1.0, disconnections=0, episodes=[], detection_delay_s={"median": None, "p95": None},
        repair_time_s={"median": None, "p95": None},
        repairs={"tried": 1, "to_ground_station": 0, "drives": 1, "succeeded": 0, "drive_outcomes": {"arrived": 1},
                 "placements": 0},
        unit_outages={"count": 1, "ended": 0}, messages={}, daemons=[], daemons_ok=daemons_ok,
        required_valid=required)


@pytest.mark.parametrize("valid, verdict", [([1, 1, 1], "kept"), ([1, 0, 1], "restored"), ([1, 1, 0], "not kept")])
def test_two_verdicts_and_the_last_line(valid, verdict):
    r = report(valid)
    assert r.network == verdict
    last = table(r).splitlines()[-1]
    assert ("SUCCEEDED" in last) == (verdict != "not kept")
    assert "daemons all up" in last and verdict.upper() in last
    assert "FAILED" in table(report(valid, daemons_ok=False)).splitlines()[-1]
    j = r.to_json()
    assert j["network"] == verdict and j["daemons_ok"] and j["success"] == (verdict != "not kept")


def test_require_valid_fails_a_mission_below_the_share():
    r = report([1, 0, 1], required=0.9)
    assert not r.meets_required and not r.success and "BELOW" in table(r).splitlines()[-1]
    assert report([1, 0, 1], required=0.5).meets_required


# --------------------------------------------------------------------------- the campaign
def test_campaign_arguments():
    from planning.errors import SightlinkError
    from sim.mission.campaign import parse_policies, parse_seeds

    assert parse_seeds("1-4") == [1, 2, 3, 4] and parse_seeds("7") == [7] and parse_seeds("5,2-3,5") == [2, 3, 5]
    assert parse_policies("none, local,none") == ["none", "local"]
    for bad in ("3-1", "a-b", "", "1-20000"):
        with pytest.raises(SightlinkError):
            parse_seeds(bad)
    with pytest.raises(SightlinkError):
        parse_policies("none,teleport")


def test_campaign_figures_against_plain_loops():
    from sim.mission.campaign import MissionSummary, aggregate
    from sim.mission.campaign import table as campaign_table

    rng = np.random.default_rng(5)
    rows = []
    for seed in range(6):
        for policy in ("none", "local"):
            k = int(rng.integers(0, 4))
            rows.append(MissionSummary(seed, policy, float(rng.random()), float(rng.random()),
                                       tuple(float(x) for x in rng.uniform(1, 60, k)), int(rng.integers(0, 5)), 0,
                                       int(rng.integers(0, 3)), 0, int(rng.integers(100, 1000)), True))
    rows = [replace(r, unit_outages_ended=min(r.unit_outages, 2), repairs_succeeded=min(r.drives, 1),
                    agreement=None if k == 0 else float(rng.random()), stale_valid=k, judged=10 + k,
                    unit_outages_young=min(k, r.unit_outages - min(r.unit_outages, 2)))
            for r, k in zip(rows, rng.integers(0, 3, len(rows)))]
    rows.append(MissionSummary(9, "local", error="no valid start", stale_valid=99))
    got = aggregate(rows, ["none", "local"])
    for policy in ("none", "local"):
        mine = [r for r in rows if r.policy == policy and r.error is None]
        f = got[policy]
        assert f["missions"] == 6 and f["failed_to_run"] == (1 if policy == "local" else 0)
        assert f["valid_mean"] == pytest.approx(sum(r.valid_fraction for r in mine) / 6)
        assert f["valid_worst"] == min(r.valid_fraction for r in mine)
        restore = sorted(x for r in mine for x in r.restore_s)
        assert f["restore_s"]["median"] == pytest.approx(np.median(restore))
        outages = sum(r.unit_outages for r in mine)
        assert f["unit_outage_success"] == (sum(r.unit_outages_ended for r in mine) / outages if outages else None)
        drives = sum(r.drives for r in mine)
        assert f["messages_per_repair"] == (sum(r.messages for r in mine) / drives if drives else None)
        judged = outages - sum(r.unit_outages_young for r in mine)
        assert f["unit_outage_success_judged"] == (sum(r.unit_outages_ended for r in mine) / judged if judged else None)
        agree = [r.agreement for r in mine if r.agreement is not None]
        assert f["agreement_mean"] == (pytest.approx(sum(agree) / len(agree)) if agree else None)
        assert (f["stale_valid"], f["judged"]) == (sum(r.stale_valid for r in mine), sum(r.judged for r in mine))
    assert "late valid" in campaign_table(got, list(range(6)))


TINY = ["--duration", "6", "--vehicles", "2", "--units", "1", "--speedup", "2"]


@pytest.mark.slow
@needs_gpsfake
def test_campaign_runs_two_tiny_missions_in_a_local_pool(capsys, tmp_path):
    import json

    from sim.cli import main

    code = main(["campaign", "--seeds", "1-2", "--policy", "none", "--workers", "2", "--json", "--keep",
                 str(tmp_path), *TINY])
    out = json.loads(capsys.readouterr().out)
    assert code == 0, out
    assert sorted(m["seed"] for m in out["missions"]) == [1, 2]
    assert all(m["error"] is None and m["daemons_ok"] and 0 <= m["valid_fraction"] <= 1 and m["problems"] == []
               for m in out["missions"])
    assert out["policies"]["none"]["missions"] == 2
    # every mission's logs kept apart, for the mission whose daemons did not all stay up
    for seed in (1, 2):
        kept = tmp_path / f"seed{seed}-none"
        assert (kept / "gs.log").exists() and "vehicle_id = 2" in (kept / "rover2.toml").read_text()
        assert {f.name for f in kept.glob("rover*.log")} == {"rover1.log", "rover2.log"}


@pytest.mark.slow
@needs_gpsfake
def test_campaign_on_a_dask_local_cluster():
    distributed = pytest.importorskip("distributed")
    from sim.mission.campaign import run_campaign
    from sim.mission.spec import MissionSpec

    spec = MissionSpec(duration_s=6.0, vehicles=2, units=1, speedup=2.0, seed=3, policy="none")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as cluster:
        seen = []
        (m,) = run_campaign([spec], scheduler=cluster.scheduler_address, progress=lambda *a: seen.append(a[:2]))
    assert seen == [(1, 1)]
    assert m.error is None and m.daemons_ok and m.seed == 3 and 0 <= m.valid_fraction <= 1


def test_the_picture_draws_labels_end_markers_and_drives(tmp_path):
    from dataclasses import replace as with_

    from sim.mission.draw import draw

    truth, q, r = scenario(ARRIVE, NEAR_ROVER1)
    drives = outcomes.judge_drives(WALLED, truth, q, r, (1, 2), UNITS, [(2, 33, 4.0, 8.0, "arrived")], RANGE)
    full = with_(report(truth.valid), truth=truth, trace=np.concatenate([q, r], axis=1),
                 fleet=truth.valid.astype(float), vehicle_ids=(1, 2), unit_ids=UNITS, drives=tuple(drives))
    out = draw(str(tmp_path / "m.png"), WALLED, full)
    assert (tmp_path / "m.png").stat().st_size > 10_000 and out.endswith("m.png")


def test_new_flags_bad_input_is_one_line_and_exit_2(capsys):
    from sim.cli import main

    for argv in (["mission", "--require-valid", "1.5"], ["mission", "--require-valid", "nan"],
                 ["mission", "--no-repair", "--policy", "central"], ["mission", "--policy", "anarchy"],
                 ["campaign", "--seeds", "x-y"], ["campaign", "--workers", "0"], ["campaign", "--policy", "none,x"],
                 ["campaign", "--world", "/nonexistent.geojson"]):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own refusals (a choice not offered) exit 2 as well
            code = exc.code
        assert code == 2, argv
        err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("usage:")
               and not line.startswith(" ")]
        assert len(err) == 1 and "error" in err[0], (argv, err)
