"""The ground-station service's status: the picture it answers with, and the client that prints it.

A status request on `FleetKeys.gs_status(station_id)` is a 16-byte nonce; the answer is the
service's picture (`picture`: vehicles, units, the newest validity report, recent decisions,
drops) sealed by the station with that nonce (`comms.station.seal_json`), so a replayed
answer is refused by the asker. `print_status` is `sightlink-gs fleet status --via-service`.
Linear in the fleet's size.
"""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from groundstation.serve.service import GroundStation


def picture(station: GroundStation) -> dict[str, Any]:
    """What `station` knows of the fleet now, as the JSON its status answer carries."""
    from comms.auction import disconnection
    from comms.fleet import state_json
    now = station.clock()
    roster = station.roster
    vehicles = [{**state_json(s), "age_s": round(now - t, 3)} for _, (s, t) in sorted(station.states.items())]
    units = [{"unit_id": b.unit_id, "x": b.x, "y": b.y, "fix": b.fix, "age_s": round(now - t, 3)}
             for _, (b, t) in sorted(station.beacons.items())]
    validity = None
    if station.reports:
        initiator, (report, t) = max(station.reports.items(), key=lambda kv: kv[1][1])
        missing = roster.ids(report.missing) or frozenset()
        validity = {"initiator": initiator, "round_id": report.round_id, "valid": report.valid,
                    "missing_vehicles": sorted(v for v in missing if v in roster.vehicles),
                    "missing_units": list(disconnection(report, roster)[0]),
                    "age_s": round(now - t, 3)}
    return {"fleet": station.config.fleet, "station_id": station.config.station_id,
            "uptime_s": round(now - station.started, 3),
            "roster": {"vehicles": list(roster.vehicles), "units": list(roster.units)},
            "vehicles": vehicles, "units": units, "validity": validity,
            "missing_since_s": {str(u): round(now - t, 3) for u, t in sorted(station.missing_since.items())},
            "decisions": station.decision_count, "recent_decisions": station.decisions[-3:],
            "drops": dict(station.drops.totals), "connected": station.transport.connected()}


def answer(station: GroundStation, payload: bytes):
    """The reply to one status request: the sealed picture, or a refusal of a malformed nonce (counted)."""
    from comms.station import NONCE_SIZE, seal_json
    from comms.transport import Reply
    if len(payload) != NONCE_SIZE:
        station.drops.count("status: bad request")
        return Reply(b"status request must be a 16-byte nonce", ok=False)
    return Reply(seal_json(station.signer, picture(station), payload))


def print_status(conn, station: int, as_json: bool, timeout: float = 3.0) -> int:
    """`sightlink-gs fleet status --via-service`: the service's picture, printed."""
    import json

    from comms.station import ask_status
    from comms.transport import FleetKeys
    from comms.zenoh_transport import ZenohTransport

    async def ask() -> dict:
        async with ZenohTransport(conn.zenoh) as transport:
            deadline = time.monotonic() + timeout
            while not transport.connected() and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            return await ask_status(transport, FleetKeys(conn.fleet), station, conn.key, timeout)

    shown = asyncio.run(ask())
    if as_json:
        print(json.dumps(shown))
        return 0
    print(f"fleet {shown['fleet']} (service {shown['station_id']}, up {shown['uptime_s']:.0f} s): "
          f"{len(shown['vehicles'])} vehicle(s), {len(shown['units'])} unit(s), "
          f"{shown['decisions']} decision(s)")
    print(f"{'id':>5} {'mode':<8} {'x':>9} {'y':>9} {'order':>10} {'age':>6}")
    for v in shown["vehicles"]:
        xy = [f"{c:>9.2f}" if c is not None else f"{'-':>9}" for c in (v["x"], v["y"])]
        print(f"{v['vehicle_id']:>5} {v['mode']:<8} {xy[0]} {xy[1]} {v['order_id'] or '-':>10} {v['age_s']:>6.1f}")
    for u in shown["units"]:
        print(f"{'unit':>5} {u['unit_id']:<8} {u['x']:>9.2f} {u['y']:>9.2f} {'':>10} {u['age_s']:>6.1f}")
    validity = shown["validity"]
    if validity is not None:
        state = "valid" if validity["valid"] else f"INVALID, units missing {validity['missing_units']}"
        print(f"validity (vehicle {validity['initiator']}, {validity['age_s']:.1f} s ago): {state}")
    return 0
