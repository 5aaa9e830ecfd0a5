"""rover.orders: the order state machine, driven by hand with telemetry snapshots.

Each test names the defect of the earlier daemon it guards against (#1 orders that hang, #2
a refused order that still drives, #3 the driven path not the checked path, #6 stale
state taken as current). The same behaviours run end to end in tests/sitl/test_rover_daemon.py.
"""

from __future__ import annotations


import pytest
from hypothesis import assume, given, settings, strategies as st

from comms.messages import Mode, OrderAck, OrderRefusal, ProgressStatus, RefusalReason, RelocationOrder
from planning.loaders import load_world
from rover.autopilot import Telemetry
from rover.config import OrderConfig
from rover.orders import CancelStart, Goto, Hold, Journal, Limits, OrderMachine, Publish, Start

WORLD = load_world("field")  # 100 m square, one obstacle spanning (36..70, 30..68)
T0 = 1000.0
MS = 1_700_000_000_000


def snap(x, y, *, t=T0, mode=Mode.GUIDED, armed=True, speed=0.0, reached=0, connected=True, **kw) -> Telemetry:
    return Telemetry(connected=connected, system_id=1, mode=int(mode), armed=armed, lat=1.0, lon=1.0,
                     x=x, y=y, groundspeed=speed, last_heartbeat=t, position_time=t, reached_count=reached, **kw)


def machine(**cfg) -> OrderMachine:
    m = OrderMachine(1, WORLD, OrderConfig(**cfg), arm=True, limits=Limits(wp_radius_m=2.0, speed_m_s=2.0))
    m.telemetry(snap(10.0, 10.0, mode=Mode.HOLD, armed=False), T0)
    return m


def order(*points, oid=7, expiry_ms=MS + 30_000) -> RelocationOrder:
    return RelocationOrder(oid, 1, tuple(points), expiry_ms)


def accept(m: OrderMachine, *points, now=T0, oid=7):
    reply, effects = m.order(order(*points, oid=oid), 0xFF00, now, MS)
    assert isinstance(reply, OrderAck) and reply.complete, reply
    assert any(isinstance(e, Start) for e in effects)
    return effects


def statuses(effects) -> list[ProgressStatus]:
    return [e.message.status for e in effects if isinstance(e, Publish)]


def started(m, oid=7, now=T0):
    return m.started(oid, None, now)


# ----------------------------------------------------------------------------- acceptance


def test_ack_comes_before_arming_and_the_start_is_an_effect():
    m = machine()
    reply, effects = m.order(order((20.0, 20.0)), 0xFF00, T0, MS)
    assert isinstance(reply, OrderAck) and reply.complete
    kinds = [type(e) for e in effects]
    assert kinds == [Journal, Start]  # journaled before anything reaches the autopilot
    assert effects[1].arm and effects[1].target == (20.0, 20.0)


@pytest.mark.parametrize("telemetry, reason", [
    (snap(10.0, 10.0, connected=False), RefusalReason.AUTOPILOT_DOWN),
    (Telemetry(connected=True, system_id=1, mode=4, armed=False, last_heartbeat=T0), RefusalReason.NO_POSITION),
    (snap(10.0, 10.0, t=T0 - 5.0), RefusalReason.NO_POSITION),  # (#6) a stale position is no position
])
def test_refusals_about_the_vehicle(telemetry, reason):
    m = machine()
    m.telemetry(telemetry, T0)
    reply, effects = m.order(order((20.0, 20.0)), 0xFF00, T0, MS)
    assert isinstance(reply, OrderRefusal) and reply.reason == reason and effects == []


def test_expired_and_too_long_lived_orders_are_refused():
    m = machine(max_expiry_s=60)
    for expiry in (MS - 1, MS + 61_000):
        reply, _ = m.order(order((20.0, 20.0), expiry_ms=expiry), 0xFF00, T0, MS)
        assert reply.reason == RefusalReason.EXPIRED


def test_grazing_legs_and_waypoints_on_an_obstacle_edge_are_refused_with_clearance():
    # (#3) "fleet goto 1 30,40 38,30 62,34" on field: (38, 30) lies on the obstacle's edge and
    # the leg to (62, 34) runs along it; with no clearance the old check let it through
    path = [(30.0, 40.0), (38.0, 30.0), (62.0, 34.0)]
    loose = machine(clearance_m=0.0)
    assert isinstance(loose.order(order(*path), 0xFF00, T0, MS)[0], OrderAck)
    strict = machine(clearance_m=0.3)
    reply, effects = strict.order(order(*path), 0xFF00, T0, MS)
    assert isinstance(reply, OrderRefusal) and effects == []
    assert (reply.reason, reply.index) == (RefusalReason.WAYPOINT_IN_OBSTACLE, 1)
    # a leg that passes 0.2 m from the obstacle's corner
    reply, _ = strict.order(order((35.8, 20.0), (35.8, 75.0)), 0xFF00, T0, MS)
    assert reply.reason == RefusalReason.LEG_BLOCKED


# ----------------------------------------------------------------------------- arrival (#1)


def test_arrival_follows_the_autopilots_radius_and_its_reached_message():
    m = machine()
    accept(m, (15.0, 10.0))
    started(m)
    # ArduPilot stops 2.4 m short of a short target it had to turn for, and says so
    effects = m.telemetry(snap(12.6, 10.0, t=T0 + 3, reached=1), T0 + 3)
    assert statuses(effects) == [ProgressStatus.ARRIVED]
    assert any(isinstance(e, Hold) for e in effects)
    assert m.active is None


def test_within_wp_radius_counts_as_arrived_without_a_message():
    m = machine()
    accept(m, (15.0, 10.0))
    started(m)
    assert statuses(m.telemetry(snap(12.5, 10.0, t=T0 + 1), T0 + 1)) == []
    assert statuses(m.telemetry(snap(13.1, 10.0, t=T0 + 2), T0 + 2)) == [ProgressStatus.ARRIVED]


def test_a_reached_message_far_from_the_target_is_not_arrival():
    m = machine()
    accept(m, (40.0, 10.0))
    started(m)
    assert m.telemetry(snap(12.0, 10.0, t=T0 + 1, reached=1), T0 + 1) == []  # a late one for an old target
    assert m.active is not None


@settings(max_examples=50, deadline=None)
@given(length=st.floats(5.0, 80.0), speed=st.floats(0.5, 5.0), stop_short=st.floats(0.0, 1.9))
def test_every_order_ends(length, speed, stop_short):
    # whatever the vehicle does — reach the target, stop short within the radius, crawl, or
    # stand still — the order reaches a final status by its deadline
    m = OrderMachine(1, WORLD, OrderConfig(clearance_m=0.3), arm=True, limits=Limits(2.0, speed))
    m.telemetry(snap(10.0, 10.0, mode=Mode.HOLD), T0)
    goal = (10.0, 10.0 + length)
    assume(goal[1] <= 98.0)
    accept(m, goal)
    started(m)
    deadline = T0 + m.deadline_for(length) + 1
    ends = []
    t = T0
    while t < deadline and not ends:
        t += 0.5
        progress = min(length - stop_short, (t - T0) * speed * 0.3)  # a slow vehicle
        effects = m.telemetry(snap(10.0, 10.0 + progress, t=t), t) + m.tick(t)
        ends = [s for s in statuses(effects) if s != ProgressStatus.EN_ROUTE]
    assert ends and ends[0] in (ProgressStatus.ARRIVED, ProgressStatus.TIMED_OUT, ProgressStatus.STALLED)


# ----------------------------------------------------------------------------- deadlines and stalls


def test_no_progress_is_stalled_and_held():
    m = machine(stall_timeout_s=5.0)
    accept(m, (10.0, 60.0))
    started(m)
    for k in range(1, 12):
        effects = m.telemetry(snap(10.0, 11.0, t=T0 + k), T0 + k) + m.tick(T0 + k)
        if ProgressStatus.STALLED in statuses(effects):
            assert any(isinstance(e, Hold) for e in effects)
            assert k >= 5
            return
    pytest.fail("never stalled")


def test_past_the_deadline_is_timed_out_and_held():
    m = machine(deadline_factor=1.0, deadline_margin_s=0.0, start_timeout_s=30.0, stall_timeout_s=1000.0)
    accept(m, (10.0, 60.0))  # 50 m at 2 m/s: 25 s + 30 s
    started(m)
    t, y = T0, 10.0
    while t < T0 + 60:
        t += 1.0
        y = min(59.0 - 5.0, y + 0.6)  # progress, but too slow
        effects = m.telemetry(snap(10.0, y, t=t), t) + m.tick(t)
        if ProgressStatus.TIMED_OUT in statuses(effects):
            assert t > T0 + 55 and any(isinstance(e, Hold) for e in effects)
            return
    pytest.fail("never timed out")


# ----------------------------------------------------------------------------- refusal is final (#2)


def test_a_start_that_outlasts_its_timeout_is_cancelled_for_good():
    m = machine(start_timeout_s=30.0)
    accept(m, (20.0, 20.0))
    assert m.tick(T0 + 29) == []
    effects = m.tick(T0 + 31)
    assert [type(e) for e in effects][:2] == [CancelStart, Hold]
    assert statuses(effects) == [ProgressStatus.FAILED]
    # the autopilot finally armed and took the target 21.6 s later: nothing follows from it
    assert m.started(7, None, T0 + 52.6) == []
    assert m.telemetry(snap(12.0, 12.0, t=T0 + 53), T0 + 53) == []
    assert m.active is None and m.order_id == 0


def test_a_start_the_autopilot_refused_holds_the_vehicle():
    m = machine()
    accept(m, (20.0, 20.0))
    effects = m.started(7, "arming rejected: Arm: Need Position Estimate", T0 + 2)
    assert any(isinstance(e, Hold) for e in effects) and statuses(effects) == [ProgressStatus.FAILED]


# ----------------------------------------------------------------------------- the driven path (#3)


def test_each_next_leg_is_checked_from_where_the_vehicle_stopped():
    # the planned leg (33, 29) → (80, 29) passes 0.7 m below the obstacle's grown lower edge
    # (y = 30 - 0.3); but the vehicle stops within WP_RADIUS of (33, 29), 1.9 m up and to
    # the right, from where the straight leg runs into the obstacle's corner
    m = machine(clearance_m=0.3)
    accept(m, (33.0, 29.0), (80.0, 29.0))
    started(m)
    effects = m.telemetry(snap(34.5, 30.2, t=T0 + 5), T0 + 5)
    assert not any(isinstance(e, Goto) for e in effects)
    assert statuses(effects) == [ProgressStatus.BLOCKED] and any(isinstance(e, Hold) for e in effects)


def test_a_clear_next_leg_is_sent_from_the_real_position():
    m = machine()
    accept(m, (20.0, 20.0), (20.0, 80.0))
    started(m)
    effects = m.telemetry(snap(19.0, 18.5, t=T0 + 5, reached=1), T0 + 5)
    assert [e.target for e in effects if isinstance(e, Goto)] == [(20.0, 80.0)]
    assert m.active.reached == 1


def test_no_fresh_position_for_the_next_leg_stops_the_order():
    m = machine()
    accept(m, (20.0, 20.0), (20.0, 80.0))
    started(m)
    effects = m.telemetry(snap(19.0, 18.5, t=T0, reached=1), T0 + 5)  # position 5 s old
    assert statuses(effects) == [ProgressStatus.BLOCKED]


# ----------------------------------------------------------------------------- links and modes


def test_link_loss_fails_the_order():
    m = machine()
    accept(m, (20.0, 20.0))
    started(m)
    effects = m.telemetry(Telemetry(connected=False, link_losses=1), T0 + 1)
    assert statuses(effects) == [ProgressStatus.FAILED]


def test_a_mode_changed_by_someone_else_aborts_without_fighting_it():
    m = machine()
    accept(m, (20.0, 60.0))
    started(m)
    effects = m.telemetry(snap(12.0, 15.0, t=T0 + 1, mode=Mode.HOLD), T0 + 1)  # e.g. the fence
    assert statuses(effects) == [ProgressStatus.ABORTED] and not any(isinstance(e, Hold) for e in effects)


def test_a_newer_order_replaces_the_running_one():
    m = machine()
    accept(m, (20.0, 60.0))
    started(m)
    reply, effects = m.order(order((25.0, 15.0), oid=8), 0xFF00, T0 + 1, MS)
    assert isinstance(reply, OrderAck)
    assert statuses(effects) == [ProgressStatus.ABORTED]
    assert m.order_id == 8 and any(isinstance(e, Start) for e in effects)


def test_mission_method_grows_the_world_by_wp_radius_and_arrives_on_the_last_item():
    m = OrderMachine(1, WORLD, OrderConfig(method="mission", clearance_m=0.3), arm=True, limits=Limits(2.0, 2.0))
    m.telemetry(snap(10.0, 10.0, mode=Mode.HOLD), T0)
    # 1.5 m from the obstacle is fine for GUIDED, not for AUTO's corner cutting
    reply, _ = m.order(order((34.5, 20.0), (34.5, 75.0)), 0xFF00, T0, MS)
    assert reply.reason == RefusalReason.LEG_BLOCKED
    accept(m, (20.0, 30.0), (20.0, 60.0))
    started(m)
    assert statuses(m.telemetry(snap(20.0, 31.0, t=T0 + 5, mode=Mode.AUTO, reached=1, mission_reached=1,
                                     mission_current=2), T0 + 5)) == []
    effects = m.telemetry(snap(20.0, 59.0, t=T0 + 9, mode=Mode.AUTO, reached=2, mission_reached=2,
                               mission_current=2), T0 + 9)
    assert statuses(effects) == [ProgressStatus.ARRIVED]


def test_drops_are_summarised_not_logged_one_by_one(caplog):
    # (#8) 21k dropped frames were 21k log lines
    import logging

    from rover.drops import Drops
    d = Drops(interval_s=10.0)
    lines = []
    with caplog.at_level(logging.WARNING, logger="rover.drops"):
        for k in range(21_000):
            d.count("bad signature" if k % 7 else "replay")
            if k % 100 == 0:
                line = d.summary(T0 + k * 0.001)  # 21 s of flood
                if line:
                    lines.append(line)
        lines.append(d.summary(T0 + 40.0))
    assert d.total == 21_000 and d.totals["replay"] == 3000
    assert 2 <= len([r for r in caplog.records if r.name == "rover.drops"]) <= 4
    assert sum(int(line.split()[1]) for line in lines if line) == 21_000


# ----------------------------------------------------------------------------- honest state (#6)


class _Quiet:
    """Enough of a transport and an autopilot for `RoverDaemon.state()`."""

    def __init__(self, telemetry: Telemetry) -> None:
        self.state = telemetry

    def connected(self) -> bool:
        return False


@pytest.mark.parametrize("telemetry", [
    Telemetry(connected=True, system_id=1, mode=0, armed=False, last_heartbeat=T0),  # before any fix
    Telemetry(connected=False, link_losses=1),  # the link went: everything the autopilot said is unknown
])
def test_the_state_never_reports_a_position_it_does_not_have(telemetry, tmp_path):
    from rover.config import parse_config
    from rover.daemon import RoverDaemon
    config = parse_config({"vehicle_id": 2, "fleet": "f", "world": "field", "state_directory": str(tmp_path),
                           "security": {"key_hex": "ab" * 16}, "autopilot": {"address": "tcp:127.0.0.1:9"},
                           "zenoh": {"listen": ["tcp/127.0.0.1:7447"]}})
    d = RoverDaemon(config, WORLD, _Quiet(telemetry), _Quiet(telemetry))
    st = d.state(T0 + 1)
    assert (st.x, st.y, st.yaw_deg, st.position_age_s) == (None, None, None, None)
    if telemetry.connected:
        assert st.mode == Mode.MANUAL and st.armed is False and st.heartbeat_age_s == pytest.approx(1.0)
    else:
        assert st.mode == Mode.UNKNOWN and st.armed is None and st.heartbeat_age_s is None
