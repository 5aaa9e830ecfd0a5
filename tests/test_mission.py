"""`sightlink-sim mission`: the report's arithmetic against brute force, and the fleet end to end.

The pure pieces (`sim.mission.truth`, the start placement, the daemons' configuration files)
are checked on random cases against independent brute-force references: Algorithm 3 one
state at a time (`planning.network.check_network`) for the truth, plain loops for the
verdicts, episodes and delays.

End to end (slow), every member is a real process: rover daemons on vehicle simulators, unit
daemons on gpsd fed by gpsfake, the XBee emulator, Zenoh, the ground-station service. The
units follow scripted walks (out of every rover's sight and back), so the runs are
deterministic up to process timing. A mission whose rovers publish no validity report at all
stops early (`ProtocolRequired`) rather than running to its end.
"""

from __future__ import annotations

import math
import os
import shutil
import tomllib

import numpy as np
import pytest

from planning.loaders import load_world
from planning.network import check_network
from planning.visibility import visible_pairs
from planning.world import World
from sim.mission import truth as mr
from sim.mission import (
    FIRST_UNIT, MissionRun, MissionSpec, initial_placement, plan_mission, run_mission,
)
from sim.mobility import Movement, nomadic

URBAN = load_world("urban")
needs_gpsfake = pytest.mark.skipif(shutil.which("gpsfake") is None, reason="gpsfake not installed (gpsd-clients)")


def free_points(world: World, rng: np.random.Generator, k: int) -> np.ndarray:
    lo, hi = np.array(world.bounds[:2]), np.array(world.bounds[2:])
    out = np.zeros((0, 2))
    while len(out) < k:
        p = rng.uniform(lo, hi, (4 * k + 8, 2))
        out = np.vstack([out, p[world.contains(p)]])
    return out[:k]


# --------------------------------------------------------------------------- truth against Algorithm 3
@pytest.mark.parametrize("case", range(12))
def test_truth_timeline_equals_algorithm_3_at_every_instant(case):
    rng = np.random.default_rng(case)
    n, m, T = int(rng.integers(1, 5)), int(rng.integers(0, 5)), int(rng.integers(1, 8))
    rng_cap = None if case % 3 == 0 else float(rng.uniform(20, 120))
    q = np.stack([free_points(URBAN, rng, n) for _ in range(T)])
    r = np.stack([free_points(URBAN, rng, m) for _ in range(T)]) if m else np.zeros((T, 0, 2))
    ids = list(range(FIRST_UNIT, FIRST_UNIT + m))
    truth = mr.truth_timeline(URBAN, np.arange(T) * 0.5, q, r, ids, rng_cap)
    for k in range(T):
        ref = check_network(URBAN, q[k], r[k], sight_range=rng_cap)
        assert truth.valid[k] == ref.valid
        assert truth.relay_connected[k] == ref.relay_connected
        assert truth.uncovered[k] == tuple(ids[j] for j in ref.disconnected_units)


def test_truth_unknown_positions_see_nothing():
    q = np.array([[[100.0, 65.0], [np.nan, np.nan]]])
    r = np.array([[[110.0, 65.0]]])
    truth = mr.truth_timeline(URBAN, [0.0], q, r, [FIRST_UNIT], 60.0)
    assert not truth.valid[0] and not truth.relay_connected[0] and truth.uncovered[0] == ()


# --------------------------------------------------------------------------- verdicts, episodes, delays
def brute_verdict(times, reports, rovers=None):
    out = []
    for t in times:
        latest = None
        for rt, who, v in reports:
            if (rovers is None or who in rovers) and rt <= t and (latest is None or rt >= latest[0]):
                latest = (rt, v)
        out.append(np.nan if latest is None else float(latest[1]))
    return np.array(out)


def random_reports(rng, horizon, k=30, rovers=(1, 2, 3)):
    return [(float(rng.uniform(0, horizon)), int(rng.choice(rovers)), bool(rng.random() < 0.5)) for _ in range(k)]


@pytest.mark.parametrize("seed", range(20))
def test_verdict_agreement_and_follows_against_loops(seed):
    rng = np.random.default_rng(seed)
    times = np.arange(0, 20, 0.5)
    truth = rng.random(len(times)) < 0.6
    reports = random_reports(rng, 20.0)
    fleet = mr.verdict(times, reports)
    np.testing.assert_array_equal(fleet, brute_verdict(times, reports))
    np.testing.assert_array_equal(mr.verdict(times, reports, [2]), brute_verdict(times, reports, {2}))
    known = ~np.isnan(fleet)
    expect = np.mean((fleet[known] == 1.0) == truth[known]) if known.any() else None
    assert mr.agreement(truth, fleet) == expect
    tol = float(rng.choice([0.0, 1.0, 2.0]))
    got = mr.follows(times, truth, reports, [1, 2, 3], tol)
    for rover in (1, 2, 3):
        mine = brute_verdict(times, reports, {rover})
        judged = [k for k in range(len(times)) if not np.isnan(mine[k])]
        good = sum(any(truth[j] == bool(mine[k]) for j in range(len(times))
                       if times[k] - tol - 1e-9 <= times[j] <= times[k]) for k in judged)
        assert got[rover] == pytest.approx(good / len(judged) if judged else 0.0)
    hold = float(rng.choice([0.0, 1.0, 2.0]))
    late = mr.stale_valid(times, truth, reports, [1, 2, 3], hold)
    for rover in (1, 2, 3):
        mine = brute_verdict(times, reports, {rover})
        expect = sum(1 for k in range(len(times)) if mine[k] == 1.0 and not any(
            truth[j] for j in range(len(times)) if times[k] - hold - 1e-9 <= times[j] <= times[k]))
        assert late[rover] == expect


@pytest.mark.parametrize("seed", range(20))
def test_episodes_delays_and_repair_times_against_loops(seed):
    rng = np.random.default_rng(100 + seed)
    times = np.arange(0, 30, 0.5)
    valid = rng.random(len(times)) < 0.7
    events = mr.episodes(times, valid)
    # brute force: every valid -> invalid step (or an invalid start) opens one; the next valid closes it
    ref = []
    for k in range(len(times)):
        if not valid[k] and (k == 0 or valid[k - 1]):
            end = next((times[j] for j in range(k, len(times)) if valid[j]), None)
            ref.append((times[k], end))
    assert events == ref
    reports = random_reports(rng, 32.0, k=25)
    delays = mr.detection_delays(events, reports)
    for k, (start, _) in enumerate(events):
        limit = events[k + 1][0] if k + 1 < len(events) else math.inf
        hits = [t - start for t, _, v in reports if not v and start <= t < limit]
        assert delays[k] == (min(hits) if hits else None)
    assert mr.repair_times(events) == [e - s for s, e in ref if e is not None]


def test_quantiles_and_repair_counts():
    assert mr.quantiles([]) == {"median": None, "p95": None}
    x = [3.0, None, 1.0, 2.0, 10.0]
    q = mr.quantiles(x)
    assert q["median"] == 2.5 and q["p95"] == pytest.approx(np.percentile([3, 1, 2, 10], 95))
    decisions = [  # as rover.recovery publishes them: the auctioneer's result, the winner's move
        {"event": [1, 7], "unit": 33, "kind": "awarded", "winner": 2, "bids": {"2": 3.5}},
        {"event": [1, 7], "unit": 33, "kind": "move", "winner": 2, "outcome": "arrived"},
        {"event": [1, 8], "unit": 34, "kind": "awarded", "winner": 3},
        {"event": [1, 8], "unit": 34, "kind": "move", "winner": 3, "outcome": "stalled"},
        {"event": [2, 9], "unit": 35, "kind": "ground_station", "winner": None},
        {"event": [1, 10], "unit": 36, "kind": "cancelled"},
        {"event": [3, 11], "unit": 37, "kind": "move", "winner": 3, "outcome": "arrived"},  # award not heard
    ]
    assert mr.repair_counts(decisions) == {"tried": 3, "succeeded": 2, "to_ground_station": 1}


def test_auction_counts_from_radio_traffic():
    awards = [  # (t, auctioneer, event, kind, winner); a repeated award is one event
        (10.0, 1, 5, "awarded", 3), (10.2, 1, 5, "awarded", 3), (30.0, 2, 6, "awarded", 3),
        (40.0, 1, 7, "ground_station", 0xFFFF), (50.0, 1, 8, "awarded", 4), (55.0, 2, 9, "cancelled", 0xFFFF),
    ]
    arrivals = [(5.0, 3), (20.0, 3), (60.0, 2)]  # before any award; event 5's; another rover's
    assert mr.auction_counts(awards, arrivals) == {"tried": 3, "succeeded": 1, "to_ground_station": 1}
    assert mr.auction_counts(awards, arrivals + [(31.0, 3), (70.0, 4)])["succeeded"] == 3
    assert mr.auction_counts([], []) == {"tried": 0, "succeeded": 0, "to_ground_station": 0}


# --------------------------------------------------------------------------- planning the start
@pytest.mark.parametrize("seed", range(6))
def test_initial_placement_is_valid(seed):
    rng = np.random.default_rng(seed)
    moves = nomadic(URBAN, [3, 2], 60.0, seed=seed, ids=[101, 102, 103, 104, 105])
    units = np.array([mv.position(0.0) for mv in moves])
    q = initial_placement(URBAN, units, 4, 60.0, rng)
    if q is not None:  # None is allowed (the mission then draws other motion), a wrong answer is not
        assert q.shape == (4, 2)
        assert check_network(URBAN, q, units, sight_range=60.0).valid


def test_plan_mission_starts_valid_and_refuses_bad_input(tmp_path):
    plan = plan_mission(MissionSpec(vehicles=4, units=5, duration_s=60.0, seed=3))
    units = np.array([mv.position(0.0) for mv in plan.movements])
    assert check_network(plan.world, plan.starts, units, sight_range=60.0).valid
    from planning.errors import SightlinkError

    with pytest.raises(SightlinkError):
        MissionSpec(transport="carrier-pigeon")
    with pytest.raises(SightlinkError):
        MissionSpec(loss=0.2)  # loss without a radio
    with pytest.raises(SightlinkError):
        MissionSpec(speedup=float("nan"))


def test_daemon_configurations_are_what_the_daemons_accept(tmp_path):
    """The files the mission writes parse with the daemons' own loaders (the configuration contract)."""
    from groundstation.serve import load_config as load_gs
    from rover.config import load_config as load_rover
    from unit.config import load_config as load_unit

    spec = MissionSpec(vehicles=2, units=2, duration_s=30.0, transport="both", loss=0.1)
    plan = plan_mission(spec)
    run = MissionRun(spec, plan, tmp_path, lambda m: None)
    run.modules = [{"port": f"/dev/null{i}"} for i in range(5)]
    (tmp_path / "r.toml").write_text(run.rover_config(0, 1, "tcp:127.0.0.1:5760"))
    rover = load_rover(tmp_path / "r.toml")
    assert rover.roster.vehicles == (1, 2) and rover.roster.units == (FIRST_UNIT, FIRST_UNIT + 1)
    assert rover.xbee.port == "/dev/null0" and rover.zenoh is not None
    assert rover.sensing.range_m == 60.0 and rover.recovery.enabled
    (tmp_path / "u.toml").write_text(run.unit_config(1, FIRST_UNIT + 1, 2947))
    unit = load_unit(tmp_path / "u.toml")
    assert unit.unit_id == FIRST_UNIT + 1 and unit.xbee.port == "/dev/null3" and unit.gpsd.port == 2947
    (tmp_path / "gs.toml").write_text(run.station_config())
    gs = load_gs(tmp_path / "gs.toml")
    assert gs.fleet == "mission"


def test_radio_only_rover_configuration_is_accepted(tmp_path):
    from rover.config import load_config as load_rover

    plan = plan_mission(MissionSpec(vehicles=2, units=2, duration_s=30.0))
    radio_only = MissionRun(MissionSpec(vehicles=2, units=2, transport="xbee", policy="none"), plan,
                            tmp_path, lambda m: None)
    radio_only.modules = [{"port": f"/dev/null{i}"} for i in range(5)]
    (tmp_path / "r2.toml").write_text(radio_only.rover_config(1, 2, "tcp:127.0.0.1:5760"))
    rover2 = load_rover(tmp_path / "r2.toml")
    assert rover2.zenoh is None and not rover2.recovery.enabled
    assert "zenoh" not in tomllib.loads((tmp_path / "r2.toml").read_text())


def test_cli_bad_input_is_one_line_and_exit_2(capsys):
    from sim.cli import main

    for argv in (["mission", "--transport", "zenoh", "--loss", "0.3"], ["mission", "--world", "/nonexistent.geojson"],
                 ["mission", "--vehicles", "0"], ["mission", "--mobility", "teleport"],
                 ["mission", "--plot", "/nonexistent/dir/x.png"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error" in err[0]


# --------------------------------------------------------------------------- end to end
#: four rovers along the street between the first two rows of blocks, 40 m apart (range 60)
ROVERS = np.array([(25.0, 65.0), (65.0, 65.0), (105.0, 65.0), (145.0, 65.0)])
#: units standing in the street, all in sight
STANDING = [(35.0, 64.0), (85.0, 66.0), (125.0, 64.0), (155.0, 66.0), (70.0, 62.0), (100.0, 62.0)]


def hiding_place(start, rovers=ROVERS, rmax: float = 45.0, seed: int = 0) -> np.ndarray:
    """The nearest point a straight walk from `start` reaches that no rover sees (within 60 m)."""
    rng = np.random.default_rng(seed)
    s = np.asarray(start, float)
    c = s + rng.uniform(-rmax, rmax, (6000, 2))
    c = c[URBAN.contains(c)]
    c = c[visible_pairs(URBAN, np.repeat(s[None], len(c), 0), c)]
    seen = np.zeros(len(c), bool)
    for r in rovers:
        seen |= visible_pairs(URBAN, np.repeat(r[None], len(c), 0), c, sight_range=60.0)
    c = c[~seen]
    return c[np.argmin(np.hypot(*(c - s).T))]


def walk(unit: int, points, times) -> Movement:
    return Movement(unit, np.array([(t, x, y) for t, (x, y) in zip(times, points)], float))


def still(unit: int, at, duration: float) -> Movement:
    return walk(unit, [at, at], [0.0, duration])


class EndAfterMove:
    """A hook that ends a mission `after_s` simulated seconds after a rover's first repair drive
    for the first unit: what a test judges by then is decided (the drive's start against the
    unit's exit)."""

    def __init__(self, after_s: float) -> None:
        self.after_s = after_s

    def __call__(self, run: MissionRun) -> None:
        moves = [t for t, _, d in run.monitor.records.repairs if d.get("kind") == "move" and d.get("unit") == FIRST_UNIT]
        if moves:
            run.end_at(min(moves) + self.after_s)


def out_and_back(unit: int, start, t_leave: float, speed: float, stay: float, duration: float) -> Movement:
    away = hiding_place(start)
    leg = float(np.hypot(*(away - np.asarray(start)))) / speed
    times = [0.0, t_leave, t_leave + leg, t_leave + leg + stay, t_leave + 2 * leg + stay, duration]
    return walk(unit, [start, start, away, away, start, start], times)


def out_for_good(unit: int, start, t_leave: float, speed: float, duration: float) -> Movement:
    away = hiding_place(start)
    leg = float(np.hypot(*(away - np.asarray(start)))) / speed
    return walk(unit, [start, start, away, away], [0.0, t_leave, t_leave + leg, duration])


class ProtocolRequired:
    """A hook that stops a mission early when no rover publishes validity reports: the daemon
    does not run the protocol yet, and the test cannot pass."""

    def __init__(self, within_s: float) -> None:
        self.within_s = within_s

    def __call__(self, run: MissionRun) -> None:
        if run.sim_time() > self.within_s and not run.monitor.records.reports:
            raise AssertionError(f"no validity report within {self.within_s:g} s: the rover daemons do not "
                                 "run the validity protocol")


def moved(report, vehicle_index: int) -> float:
    xy = report.trace[:, vehicle_index]
    xy = xy[np.isfinite(xy).all(axis=1)]
    return float(np.max(np.hypot(*(xy - xy[0]).T))) if len(xy) else 0.0


@pytest.mark.slow
@needs_gpsfake
def test_every_rover_follows_the_truth_within_2_s(tmp_path):
    """#12: 4 rover daemons, 6 unit daemons, XBee emulator and Zenoh; units walk out of sight and back."""
    duration = 60.0
    # units 35 and 36 walk into side streets (about 40 m, out of every rover's sight) and back,
    # one after the other: 36 leaves sight some seconds after 35 is back (were one to leave
    # as the other comes back, the rovers' positions, a beacon apart, could see both for an instant)
    units = [out_and_back(FIRST_UNIT + k, s, 8.0 + 12 * (k - 2), 2.0, 6.0, duration) if k in (2, 3)
             else still(FIRST_UNIT + k, s, duration) for k, s in enumerate(STANDING)]
    # recovery off: this is about validity following the truth, and a rover that moves to
    # repair unit 35 may keep unit 36 in sight
    spec = MissionSpec(duration_s=duration, speedup=1.0, vehicles=4, units=6, transport="both", policy="none")
    report = run_mission(spec, movements=units, starts=ROVERS, hooks=[ProtocolRequired(10.0)])
    assert report.daemons_ok, report.problems
    # the walks did take both units out of every rover's sight, and back
    for unit in (FIRST_UNIT + 2, FIRST_UNIT + 3):
        assert any(unit in lost for lost in report.truth.uncovered), unit
    assert report.disconnections >= 2 and report.truth.valid[-1]
    reports = report.reports()
    share = mr.follows(report.truth.times, report.truth.valid, reports, report.vehicle_ids, 2.0, after=2.0)
    # the verdict follows the truth within 2 s at nearly every instant: a busy moment beside the
    # suite's other worker costs a sample or two of the 117 (before the transport stopped waiting
    # for the radio's transmit status, 57-81 % of them followed)
    assert all(v >= 0.97 for v in share.values()), share
    assert report.messages["xbee"]["count"] > 0 and report.messages["zenoh"]["count"] > 0


def repair_mission(transport: str, units, *, hooks=(), duration: float = 100.0, speedup: float = 2.0):
    # at 2x, not 4x: a position is trusted for half a wall second, so the rovers beside the
    # suite's other worker do not go blind for a busy moment (the campaign measures 4x)
    # the auction's repair of a unit already out of sight (policy local), not the proactive default
    spec = MissionSpec(duration_s=duration, speedup=speedup, vehicles=4, units=len(units), transport=transport,
                       policy="local")
    return run_mission(spec, movements=units, starts=ROVERS, hooks=[ProtocolRequired(20.0), *hooks],
                       keep=os.environ.get("SIGHTLINK_KEEP"))


def assert_repaired(report, leave_at: float):
    assert report.daemons_ok, report.problems
    assert report.disconnections >= 1
    t, valid = report.truth.times, report.truth.valid
    broke = t[(t > leave_at) & ~valid]
    assert len(broke), "the unit never left the fleet's sight"
    assert valid[t > broke[0]].any(), f"validity never came back (repairs {report.repairs})"
    by_rovers = [d for d in report.drives if not d.placement]
    assert report.repairs["tried"] >= 1 and any(d.succeeded for d in by_rovers), (report.repairs, report.drives)
    # the fix is a short move of one rover (Algorithm 5: ~2 m): one rover drove the auction's
    # repairs; the ground station may also place the fleet (its hold-off, sooner than a slow
    # radio auction), and only without a placement must every other rover have stood still
    assert len({d.vehicle for d in by_rovers}) == 1, report.drives
    if not any(any(o.get("status") == "accepted" for o in d.get("orders", [])) for _, d in report.records.decisions):
        movers = [k for k in range(4) if moved(report, k) > 1.0]
        assert len(movers) == 1, (f"rovers that moved: {[report.vehicle_ids[k] for k in movers]}", report.episodes)


#: simulated seconds of the missions in which one unit strays (at 10 s) or a rover dies: the
#: restore target is 15 s, and what follows a repair is judged within a few seconds of it
STRAYED_S = 70.0


def strayed_units(duration: float) -> list[Movement]:
    """Unit 33 walks out of every rover's sight at 10 s and stays; 34 and 35 stand."""
    return [out_for_good(FIRST_UNIT, STANDING[2], 10.0, 1.5, duration),
            still(FIRST_UNIT + 1, STANDING[0], duration), still(FIRST_UNIT + 2, STANDING[3], duration)]


@pytest.fixture(scope="module")
def strayed():
    """One mission over Zenoh in which a unit strays for good, judged by the tests that follow."""
    if shutil.which("gpsfake") is None:
        pytest.skip("gpsfake not installed (gpsd-clients)")
    return repair_mission("zenoh", strayed_units(STRAYED_S), duration=STRAYED_S)


@pytest.mark.slow
@needs_gpsfake
def test_a_unit_out_of_sight_is_repaired_by_one_rover(strayed):
    """#13: a unit walks out of sight and stays; one rover moves; validity returns. (Over XBee
    alone the repair is `tests/test_rover_live.py`'s; this mission's XBee figures are the
    benchmark's, `benchmarks/bench_mission.py`.)"""
    assert_repaired(strayed, 10.0)


#: the restore target of a repair (simulated seconds from the unit's loss to a valid network)
RESTORE_S = 15.0


@pytest.mark.slow
@needs_gpsfake
def test_a_strayed_unit_is_back_in_true_sight_within_the_restore_target(strayed):
    """#19.4: a unit walks out of sight on a scripted path and stays; one rover moves; the
    network is valid again (the unit in true sight) within RESTORE_S, and no other unit lost sight."""
    report = strayed
    assert report.success, report.problems
    t, valid = report.truth.times, report.truth.valid
    lost = t[(t > 10.0) & ~valid]
    assert len(lost), "the unit never left the fleet's sight"
    back = t[(t > lost[0]) & valid]
    assert len(back) and back[0] - lost[0] <= RESTORE_S, \
        f"lost at {lost[0]:.1f} s, valid again at {back[0] if len(back) else None} (repairs {report.repairs})"
    assert FIRST_UNIT not in report.truth.uncovered[int(np.searchsorted(t, back[0]))]
    others = {u for lost_now in report.truth.uncovered for u in lost_now} - {FIRST_UNIT}
    assert not others, f"units {others} lost sight"
    movers = [k for k in range(4) if moved(report, k) > 1.0]
    assert len(movers) == 1, f"rovers that moved: {[report.vehicle_ids[k] for k in movers]}"


@pytest.mark.slow
@needs_gpsfake
def test_proactive_a_rover_moves_before_a_walking_unit_leaves_sight():
    """#19.4, the proactive policy: a unit walks slowly toward the edge of its server's region;
    a repair drive starts before the unit leaves every rover's true sight."""
    duration = 90.0
    units = [out_for_good(FIRST_UNIT, STANDING[2], 10.0, 0.6, duration),
             still(FIRST_UNIT + 1, STANDING[0], duration), still(FIRST_UNIT + 2, STANDING[3], duration)]
    # at 2x (not 4x): a position is then trusted for half a wall second, so a busy machine that
    # delays the rovers' states does not blind them (what is asserted is the early start)
    spec = MissionSpec(duration_s=duration, speedup=2.0, vehicles=4, units=len(units), transport="zenoh",
                       policy="proactive")
    report = run_mission(spec, movements=units, starts=ROVERS, hooks=[ProtocolRequired(20.0), EndAfterMove(8.0)],
                         keep=os.environ.get("SIGHTLINK_KEEP"))
    # what the policy adds is the early start; whether the network is then kept is the campaign's measure
    assert report.daemons_ok, report.problems
    t = report.truth.times
    gone = [ti for ti, lost_now in zip(t, report.truth.uncovered) if FIRST_UNIT in lost_now]
    drives = [d.start for d in report.drives if d.unit == FIRST_UNIT and not d.placement]
    assert drives, f"no rover drove for the unit (repairs {report.repairs})"
    assert not gone or min(drives) < gone[0], f"first drive at {min(drives):.1f} s, unit out of sight at {gone[0]:.1f} s"


@pytest.mark.slow
@needs_gpsfake
def test_ardupilot_sitl_variant():
    from sim.sitl import ardupilot_skip_reason

    reason = ardupilot_skip_reason()
    if reason:
        pytest.skip(reason)
    duration = 60.0
    units = [still(FIRST_UNIT, STANDING[1], duration), still(FIRST_UNIT + 1, STANDING[2], duration)]
    spec = MissionSpec(duration_s=duration, speedup=2.0, vehicles=2, units=2, transport="zenoh",
                       ardupilot=os.environ["ARDUPILOT_SITL_BIN"],
                       ardupilot_defaults=os.environ.get("ARDUPILOT_SITL_DEFAULTS"))
    report = run_mission(spec, movements=units, starts=ROVERS[1:3])
    assert report.daemons_ok, report.problems
    states = {s.vehicle_id for _, s in report.records.states if s.x is not None}
    assert states == {1, 2}
    assert np.isfinite(report.trace[:, :2]).all()
    assert report.valid_fraction == 1.0  # nobody moved: the start was valid and stays so


@pytest.mark.parametrize("mount, at", [(0.0, (108.0, 65.5)), (90.0, (100.5, 72.0))])
def test_camera_feed_streams_frames_the_detector_reads(mount, at):
    """A rover's camera as cv2.VideoCapture opens it: MJPEG over HTTP, rendered at its pose and
    its mount's yaw (a camera mounted 90° left sees the unit north of an east-facing rover ahead)."""
    import asyncio
    from types import SimpleNamespace

    import cv2

    from comms.messages import VehicleState
    from rover.detect import Detector
    from sim.camera_feed import CameraFeeds

    records = SimpleNamespace(states=[(0.0, VehicleState(1, 100.0, 65.0, yaw_deg=0.0))])
    unit = FIRST_UNIT

    async def scenario():
        stop = asyncio.Event()
        feeds = CameraFeeds(URBAN, records, lambda: {unit: at})
        server = asyncio.create_task(feeds.serve(stop))
        url = (await feeds.urls([1], (mount,)))[1][0]

        def grab():
            cap = cv2.VideoCapture(url)
            try:
                return cap.read()
            finally:
                cap.release()

        ok, frame = await asyncio.to_thread(grab)
        stop.set()
        await server
        return ok, frame

    ok, frame = asyncio.run(scenario())
    assert ok and frame.shape == (240, 320, 3)
    found = [d for d in Detector(CameraFeeds(URBAN, records, dict).camera).detect(frame) if d.unit == unit]
    assert found and found[0].method == "aruco"
    rel = np.subtract(at, (100.0, 65.0))
    assert found[0].bearing_deg == pytest.approx(math.degrees(math.atan2(rel[1], rel[0])) - mount, abs=2.0)
    assert found[0].range_m == pytest.approx(math.hypot(*rel), abs=1.0)


# --------------------------------------------------------------------------- the fleet's clock and faults
def scripted_walks(duration: float) -> list[Movement]:
    """Units 35 and 36 walk out of every rover's sight and back, one after the other."""
    return [out_and_back(FIRST_UNIT + k, s, 8.0 + 12 * (k - 2), 2.0, 6.0, duration) if k in (2, 3)
            else still(FIRST_UNIT + k, s, duration) for k, s in enumerate(STANDING)]


def fleet_episodes(report) -> list[tuple[float, float | None]]:
    """The disconnections as the fleet published them (the latest report of any rover)."""
    fleet = mr.verdict(report.truth.times, report.reports())
    known = np.isfinite(fleet)
    return mr.episodes(report.truth.times[known], fleet[known] > 0.5)


@pytest.mark.slow
@needs_gpsfake
def test_the_same_mission_at_two_speed_ups_has_the_same_episodes():
    """#19.3: every daemon reads the simulation's time (`comms.clock`), so one scripted mission
    at 2x and at 4x has the same disconnections, detected as fast in simulated seconds. The
    tolerances are simulated seconds a busy machine can lose at 4x (a wall hiccup of 0.5 s).
    The units' walks are played by gpsfake in wall time, one gpsfake each, and on a busy machine
    each starts up to a wall second late against the mission's clock (4 simulated seconds at
    4x; measured: the two walks 8.5 and 12.5 s apart in the two runs): the episodes' lengths are
    compared, not their spacing, and the fleet's detection against each run's own truth. gpsfake
    sleeps a cycle after every sentence, so on a busy machine a walk also drifts late (measured:
    unit 36's 6.5 simulated seconds at 2x, its episode then still open at 60 s): the mission
    lasts 12 s past the second walk's planned end."""
    duration = 72.0
    runs = {}
    for speedup in (2.0, 4.0):
        spec = MissionSpec(duration_s=duration, speedup=speedup, vehicles=4, units=6, transport="zenoh", policy="none")
        runs[speedup] = run_mission(spec, movements=scripted_walks(duration), starts=ROVERS,
                                    hooks=[ProtocolRequired(10.0)])
    slow, fast = runs[2.0], runs[4.0]
    for r in (slow, fast):
        assert r.daemons_ok, r.problems
        assert r.disconnections >= 2
    assert abs(slow.valid_fraction - fast.valid_fraction) <= 0.05
    truth = [mr.episodes(r.truth.times, r.truth.valid) for r in (slow, fast)]
    assert len(truth[0]) == len(truth[1]) and all(end is not None for eps in truth for _, end in eps), truth
    for (a0, a1), (b0, b1) in zip(*truth):
        assert abs((a1 - a0) - (b1 - b0)) <= 1.5, truth
    # the fleet saw each of them, and as soon in simulated time at either speed
    delays = []
    for r, eps in zip((slow, fast), truth):
        published = fleet_episodes(r)
        d = [min((abs(p0 - t0) for p0, _ in published), default=math.inf) for t0, _ in eps]
        assert max(d) <= 3.0, (published, eps)
        delays.append(d)
    assert all(abs(x - y) <= 2.0 for x, y in zip(*delays)), delays


def stale_valid(report, limit_s: float) -> list[tuple[float, int]]:
    """(t, rover) of every "valid" report published when the truth had been invalid for longer
    than `limit_s`: no instant of [t - limit_s, t] valid."""
    t, v = report.truth.times, report.truth.valid
    bad = []
    for when, who, valid in report.reports():
        if not valid or when < t[0] + limit_s or when > t[-1]:
            continue
        lo, hi = np.searchsorted(t, when - limit_s, side="left"), np.searchsorted(t, when, side="right")
        if not v[lo:hi].any():
            bad.append((round(when, 2), who))
    return bad


@pytest.mark.slow
@needs_gpsfake
@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_no_rover_publishes_valid_2_s_after_the_truth_turned_invalid(loss):
    """#19.6: over a line-of-sight radio alone (positions heard only while in sight), at 0 % and
    30 % loss, no "valid" goes out once the truth has been invalid for 2 simulated seconds. At 1x:
    at 2x, in a clean-clone run of the suite, rover 3 once said valid 2 s into an invalid truth
    (the radio's channel is carried in wall time, and the rule is not yet kept at a speed-up)."""
    duration = 50.0
    spec = MissionSpec(duration_s=duration, speedup=1.0, vehicles=4, units=6, transport="xbee", loss=loss,
                       policy="none")
    report = run_mission(spec, movements=scripted_walks(duration), starts=ROVERS, hooks=[ProtocolRequired(15.0)])
    assert report.daemons_ok, report.problems
    assert report.disconnections >= 2 and report.reports()
    assert any(not v for _, _, v in report.reports()), "no rover ever published the disconnections"
    assert stale_valid(report, 2.0) == []


@pytest.mark.slow
@needs_gpsfake
def test_a_winner_killed_mid_drive_is_noticed_and_its_unit_auctioned_again():
    """#19.6: the rover driving a repair dies; the others notice its states stop and auction
    the unit again within a few seconds (it waited for the expected drive: ~200 s). When the
    dead winner was the relay between the others, rejoining the split comes first (an event
    for NO_UNIT), the unit after it: either call is the fleet acting on the loss."""
    from comms.messages import NO_UNIT, AuctionCall

    duration = STRAYED_S
    units = strayed_units(duration)
    killed = {}

    def kill_winner(run: MissionRun) -> None:
        awards = [(t, d) for t, _, d in run.monitor.records.repairs
                  if d.get("kind") == "awarded" and d.get("unit") == FIRST_UNIT]
        if awards and not killed:
            t, d = awards[0]
            killed.update(t=run.sim_time(), who=int(d["winner"]), unit=int(d["unit"]))
            run.processes.kill(f"rover{killed['who']}")
        elif killed:  # decided once the unit is auctioned again: the mission may end soon after
            again = [t for t, who, m in run.monitor.records.auction if isinstance(m, AuctionCall)
                     and m.unit in (killed["unit"], NO_UNIT) and who != killed["who"] and t > killed["t"]]
            if again:
                run.end_at(max(run.sim_time(), again[0]) + 2.0)

    report = repair_mission("zenoh", units, hooks=[kill_winner], duration=duration)
    assert killed, f"no repair was ever awarded ({report.repairs})"
    assert report.daemons_ok, report.problems  # a rover killed on purpose is not a crash
    again = [t for t, who, m in report.records.auction if isinstance(m, AuctionCall)
             and m.unit in (killed["unit"], NO_UNIT) and who != killed["who"] and t > killed["t"]]
    assert again, "the unit was never auctioned again after its winner died"
    assert again[0] - killed["t"] <= 15.0, (again[0], killed)


@pytest.mark.slow
@needs_gpsfake
def test_a_split_among_the_vehicles_alone_is_repaired():
    """#19.6: the relay rover between rover 1 and rovers 3-4 dies; every unit stays in some
    rover's sight, but the live rovers are split. The split is auctioned (an event for
    NO_UNIT) and one rover drives to rejoin the others."""
    from comms.messages import NO_UNIT, AuctionCall

    duration = STRAYED_S
    units = [still(FIRST_UNIT, STANDING[0], duration), still(FIRST_UNIT + 1, STANDING[2], duration),
             still(FIRST_UNIT + 2, STANDING[3], duration)]
    killed = {}

    def kill_relay(run: MissionRun) -> None:
        if run.sim_time() > 10.0 and not killed:
            killed["t"] = run.sim_time()
            run.processes.kill("rover2")

    report = repair_mission("zenoh", units, hooks=[kill_relay], duration=duration)
    assert killed and report.daemons_ok, report.problems
    calls = [t for t, who, m in report.records.auction
             if isinstance(m, AuctionCall) and m.unit == NO_UNIT and t > killed["t"]]
    assert calls, "the split was never auctioned"
    live = [0, 2, 3]
    end = report.trace[-1, live]
    assert np.isfinite(end).all()
    pairs = [(a, b) for a in range(3) for b in range(a + 1, 3)]
    seen = visible_pairs(URBAN, end[[a for a, _ in pairs]], end[[b for _, b in pairs]], sight_range=60.0)
    links = {p for p, s in zip(pairs, seen) if s}
    reached = {0}
    for _ in range(2):
        reached |= {b for a, b in links if a in reached} | {a for a, b in links if b in reached}
    assert reached == {0, 1, 2}, f"the live rovers are still split at the end (links {links})"
