"""Local recovery's decisions (rover.recovery) and the camera rig (rover.sensing), without a fleet:
what a rover does when a unit may be lying about its position (bounded trust, #20.4), when a
unit is about to leave sight (the proactive policy), and what a rig of cameras counts as seen.

LocalRecovery runs here on a real parsed configuration, the real auction node and the real
planning code; only the transport is a stub (nothing is sent: the tests read the node's events
and the rover's drive calls).
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from comms.messages import UnitBeacon, VehicleState
from comms.protocol import Decision
from planning.visibility import visible
from planning.loaders import load_world
from rover.config import config_text, parse_config
from rover.drops import Drops
from rover.network import FleetPicture
from rover.recovery import LocalRecovery
from rover.sensing import Rig, Sighting, seen_from_geometry, sighted_at

FIELD = load_world("field")  # 100 m square, one concave obstacle within (36..70, 30..68)


class StubTransport:
    def subscribe(self, key, handler):
        class Sub:
            def close(self):
                pass
        return Sub()

    async def publish(self, key, payload):
        return None


def recovery(tmp_path, me=1, proactive=False, min_interval_s=4.0, vehicles=(1, 2), settled=True):
    import tomllib

    text = config_text(me, "t", "field", "tcp:127.0.0.1:5760", key_hex="11" * 32, connect=["tcp/127.0.0.1:7447"],
                       tables={"roster": {"vehicles": list(vehicles), "units": [10, 11]},
                               "recovery": {"proactive": proactive, "min_interval_s": min_interval_s,
                                            "proactive_lead_s": 8.0, "dwell_s": 4.0}})
    config = parse_config(tomllib.loads(text))
    picture = FleetPicture.empty()
    drives = []
    rec = LocalRecovery(config, FIELD, StubTransport(), picture, pose=lambda: (10.0, 10.0, 0.0),
                        drive=drives.append, busy=lambda: False, drops=Drops("test"))
    if settled:
        rec._settled_at, rec._formed = -math.inf, True
    return rec, picture, drives


def invalid(missing_units, covered=(1, 2)) -> Decision:
    return Decision(1, 1, False, frozenset(covered), (), tuple(missing_units), 0, 0, 0.0)


def events(rec) -> list:
    return [a for a in rec.node._auctions.values()]


def test_a_unit_is_not_auctioned_again_within_the_interval_after_an_award(tmp_path):
    import time

    rec, pic, _ = recovery(tmp_path, min_interval_s=4.0)
    pic.heard_beacon(UnitBeacon(10, 80.0, 80.0), now=time.monotonic() - 50)
    rec.repaired_at[10] = time.monotonic()
    rec._emit = lambda outputs: None  # no loop here: the node's events are what is read
    rec.on_decision(invalid([10]))
    assert not events(rec), "auctioned within min_interval_s of its last award"
    rec.repaired_at[10] -= 5.0
    rec.on_decision(invalid([10]))
    assert [a.unit for a in events(rec)] == [10]


def test_a_unit_whose_beacon_a_camera_disputes_is_not_acted_on(tmp_path):
    import time

    rec, pic, _ = recovery(tmp_path)
    pic.heard_beacon(UnitBeacon(10, 80.0, 80.0), now=time.monotonic() - 50)
    pic.disputed_until[10] = time.monotonic() + 10.0
    rec._emit = lambda outputs: None
    rec.on_decision(invalid([10]))
    assert not events(rec)
    pic.disputed_until[10] = time.monotonic() - 0.1
    rec.on_decision(invalid([10]))
    assert [a.unit for a in events(rec)] == [10]


def test_a_path_outside_the_world_is_never_driven(tmp_path):
    from comms.auction import Move
    from planning.repair import RepairBid

    rec, _, drives = recovery(tmp_path)
    rec.node.holding = (1, 7)
    path = np.array([[10.0, 10.0, 0.0], [60.0, 10.0, 0.0], [150.0, 10.0, 0.0]])  # leaves the 100 m world
    rec._paths[(1, 7)] = RepairBid(1, 10, True, 140.0, path=path)
    decided = []
    rec._decide = decided.append
    asyncio.run(rec._start_move(Move((1, 7), 10, 140.0)))
    assert not drives and decided and decided[0]["outcome"] == "refused: outside the world"
    assert rec.node.holding is None


def test_a_bid_for_a_unit_that_claims_to_be_outside_the_world_is_no_bid(tmp_path):
    rec, pic, _ = recovery(tmp_path)
    bid = rec._plan_bid(10, math.inf, [1, 2], np.array([[10.0, 10.0, 0.0], [10.0, 50.0, 0.0]]), [10, 11],
                        np.array([[500.0, 500.0], [20.0, 20.0]]))
    assert bid is None


def test_proactive_on_a_unit_walking_out_of_sight_is_auctioned_before_it_is_lost(tmp_path):
    """Unit 10 walks east along y = 75 toward the obstacle's shadow: in sight of rover 1 now,
    out of it within the lead; the valid round starts an event for it (proactive on), and not
    with proactive off, nor for unit 11 that stands still."""
    import time

    for proactive in (True, False):
        rec, pic, _ = recovery(tmp_path, proactive=proactive)
        now = time.monotonic()
        pic.heard_state(VehicleState(2, 10.0, 50.0, 0.0), now=now)
        pic.heard_beacon(UnitBeacon(10, 20.0, 75.0), now=now - 40.0)
        pic.heard_beacon(UnitBeacon(10, 22.0, 75.0), now=now - 39.0)
        pic.velocity[10] = (6.0, 0.0)
        pic.units[10] = Sighting(30.0, 75.0, now)
        pic.heard_beacon(UnitBeacon(11, 20.0, 20.0), now=now - 40.0)
        pic.units[11] = Sighting(20.0, 20.0, now)
        q = np.array([[10.0, 10.0], [10.0, 50.0]])
        assert visible(FIELD, q, np.array([[30.0, 75.0]])).any()  # in sight now
        ahead = np.array([[30.0 + 6.0 * t, 75.0] for t in (4.0, 6.0, 8.0)])
        assert not visible(FIELD, q, ahead).any(axis=0).all()  # out of sight within the lead
        rec._emit = lambda outputs: None
        rec.on_decision(Decision(1, 1, True, frozenset({1, 2}), (), (), 0, 0, 0.0))
        opened = [a.unit for a in events(rec)]
        assert opened == ([10] if proactive else []), (proactive, opened)


def test_a_round_that_left_out_a_live_vehicle_opens_events_only_for_units_the_picture_shows_unseen(tmp_path):
    """Vehicle 3 is heard but did not answer the round (late on a busy machine): unit 10, which
    only 3 sees, is missing from the round yet in sight, so nothing is auctioned; once the
    picture too shows 10 out of every vehicle's sight, it is. With 3 silent for `lost_s`
    (dead), the round is judged as it is."""
    import time

    rng = np.random.default_rng(3)
    q = np.array([[10.0, 10.0], [10.0, 50.0], [30.0, 90.0]])
    c = rng.uniform(2, 98, (4000, 2))
    c = c[FIELD.contains(c)]
    sees = np.stack([visible(FIELD, q[k:k + 1], c)[0] for k in range(3)])
    only3 = c[sees[2] & ~sees[0] & ~sees[1]][0]
    nobody = c[~sees.any(axis=0)][0]
    assert visible(FIELD, q[1:2], q[2:3])[0, 0] and visible(FIELD, q[:1], q[1:2])[0, 0]  # one relay network

    def setup(unit_at, heard_3_ago=0.0):
        rec, pic, _ = recovery(tmp_path, vehicles=(1, 2, 3))
        now = time.monotonic()
        pic.heard_state(VehicleState(2, *q[1], 0.0), now=now)
        pic.heard_state(VehicleState(3, *q[2], 0.0), now=now - heard_3_ago)
        pic.heard_beacon(UnitBeacon(10, *unit_at), now=now - 40.0)
        pic.units[10] = Sighting(*unit_at, now)
        rec._emit = lambda outputs: None
        rec.on_decision(invalid([10], covered=(1, 2)))
        return [a.unit for a in events(rec)]

    assert setup(only3) == []
    assert setup(nobody) == [10]
    assert setup(only3, heard_3_ago=60.0) == [10]


class ManualClock:
    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def stamp_ms(self) -> int:
        return int(self.t * 1000)


def test_no_event_before_every_vehicle_of_the_roster_was_heard_or_given_up_on(tmp_path):
    """A rover just started does not act while a vehicle of its roster has never been heard
    (it may still be starting: the fleet is not formed), nor within `settle_s` of the last one's
    first state; one never heard is given up on `FORM_S` settle times after the start."""
    from rover.recovery import FORM_S

    def fleet(hear_2_at):
        rec, pic, _ = recovery(tmp_path, settled=False)
        clock = rec.clock = ManualClock(1000.0)
        rec._started_at, rec._settled_at = clock.t, clock.t + rec.settle_s
        pic.heard_beacon(UnitBeacon(10, 80.0, 80.0), now=clock.t - 100.0)
        rec._emit = lambda outputs: None
        opened = []
        for dt in np.arange(0.0, FORM_S * rec.settle_s + 2.0, 0.5):
            clock.t = 1000.0 + dt
            if hear_2_at is not None and abs(dt - hear_2_at) < 0.25:
                rec.heard_state(VehicleState(2, 10.0, 50.0, 0.0), clock.t)
            if not events(rec):
                rec.on_decision(invalid([10], covered=(1,) if hear_2_at is None or dt < hear_2_at else (1, 2)))
                if events(rec):
                    opened.append(dt)
        return rec, opened

    rec, opened = fleet(hear_2_at=2 * rec_settle(tmp_path))
    assert opened and opened[0] == pytest.approx(3 * rec.settle_s, abs=0.5)
    rec, opened = fleet(hear_2_at=None)
    assert opened and opened[0] == pytest.approx(FORM_S * rec.settle_s, abs=0.5)


def rec_settle(tmp_path) -> float:
    return recovery(tmp_path)[0].settle_s


# ----------------------------------------------------------------------------- the camera rig


def test_the_rig_footprint_is_its_sectors_within_range():
    rig = Rig((0.0, 90.0), (60.0, 60.0), (30.0, 30.0))
    pts = np.array([[20, 0], [0, 20], [-20, 0], [0, -20], [40, 0], [20, 11], [20, 12]], float)
    # ahead, left (the 90° camera), behind, right, too far, 28.8° off ahead (in), 30.96° (out)
    assert rig.covers(0.0, 0.0, 0.0, pts).tolist() == [True, True, False, False, False, True, False]
    # the rover turned to face north: the forward camera looks north, the other west
    assert rig.covers(0.0, 0.0, math.pi / 2, pts[:4]).tolist() == [False, True, True, False]


def test_where_the_rig_looks_only_detection_counts_and_elsewhere_geometry():
    rig = Rig((0.0,), (60.0,), (30.0,))
    units = {10: Sighting(20.0, 10.0, 0.0), 11: Sighting(10.0, 25.0, 0.0), 12: Sighting(5.0, 20.0, 0.0)}
    me = (10.0, 10.0)
    # rover faces east: unit 10 (10 m ahead) is in the footprint, 11 and 12 (north) are not
    base = seen_from_geometry(FIELD, me, {}, units, 0.0)
    assert set(base.units) == {10, 11, 12}
    fused = seen_from_geometry(FIELD, me, {}, units, 0.0, rig=rig, yaw=0.0, camera_units=())
    assert fused.units == (11, 12) and fused.by_camera == ()
    fused = seen_from_geometry(FIELD, me, {}, units, 0.0, rig=rig, yaw=0.0, camera_units=(10,))
    assert fused.units == (10, 11, 12) and fused.by_camera == (10,)
    # no heading known: nobody knows where the camera looks, geometry answers everywhere
    assert seen_from_geometry(FIELD, me, {}, units, 0.0, rig=rig, yaw=None).units == (10, 11, 12)


def test_a_detection_is_placed_by_pose_mount_and_bearing():
    x, y = sighted_at((10.0, 10.0, math.pi / 2), 90.0, 10.0, 5.0)  # facing north, camera west, 10° left of it
    a = math.radians(190.0)
    assert (x, y) == pytest.approx((10.0 + 5 * math.cos(a), 10.0 + 5 * math.sin(a)))
