"""Send one vehicle a signed order and wait for its outcome.

    python examples/send_order.py --fleet demo --identity gs-65280.key --roster roster.json \
        --authority authority.pub --connect tcp/127.0.0.1:7447 3 40,12.5 60,20

The order goes to `sightlink/@v1/<fleet>/vehicle/<id>/order`, signed with the ground station's
own identity (its id, 65280 by default, is in the file name `sightlink-gs fleet keys` gives
it); the vehicle checks it against the roster, acks it before arming, drives it and reports
its progress, which `FleetClient.send_order` follows until the final status.
"""

import argparse
import asyncio
import json

from comms.auth import Credentials, Role
from comms.fleet import GROUND_STATION_ID, fleet_client
from comms.zenoh_transport import ZenohSettings


async def main(settings: ZenohSettings, fleet: str, credentials: Credentials, vehicle: int,
               waypoints: list[tuple[float, float]]) -> str:
    async with fleet_client(fleet, credentials, settings) as client:
        outcome = await client.send_order(vehicle, waypoints)
    print(json.dumps(outcome.to_json()))
    return outcome.status


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fleet", default="demo")
    parser.add_argument("--identity", required=True, help="this ground station's key, gs-ID.key (mode 0600)")
    parser.add_argument("--roster", required=True, help="the fleet's signed roster.json")
    parser.add_argument("--authority", required=True, help="the authority's public key, authority.pub")
    parser.add_argument("--station", type=int, default=GROUND_STATION_ID, help="this ground station's id")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="a Zenoh endpoint of the fleet")
    parser.add_argument("vehicle", type=int)
    parser.add_argument("waypoints", nargs="+", help="X,Y in metres in the world's frame")
    args = parser.parse_args()
    points = [tuple(float(v) for v in w.split(",")) for w in args.waypoints]
    creds = Credentials.from_files(args.station, args.identity, args.roster, args.authority, fleet=args.fleet,
                                   role=Role.GROUND_STATION)
    status = asyncio.run(main(ZenohSettings(connect=(args.connect,)), args.fleet, creds, args.vehicle, points))
    raise SystemExit(0 if status == "arrived" else 1)
