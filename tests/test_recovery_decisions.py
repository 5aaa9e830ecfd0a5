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


def recovery(tmp_path, me=1, proactive=False, min_interval_s=4.0):
    import tomllib

    text = config_text(me, "t", "field", "tcp:127.0.0.1:5760", key_hex="11" * 32, connect=["tcp/127.0.0.1:7447"],
                       tables={"roster": {"vehicles": [1, 2], "units": [10, 11]},
                               "recovery": {"proactive": proactive, "min_interval_s": min_interval_s,
                                            "proactive_lead_s": 8.0, "dwell_s": 4.0}})
    config = parse_config(tomllib.loads(text))
    picture = FleetPicture.empty()
    drives = []
    rec = LocalRecovery(config, FIELD, StubTransport(), picture, pose=lambda: (10.0, 10.0, 0.0),
                        drive=drives.append, busy=lambda: False, drops=Drops("test"))
    rec._settled_at = -math.inf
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
