"""Send one vehicle a signed order and wait for its outcome.

    python examples/send_order.py --fleet demo --key-file master.key --connect tcp/127.0.0.1:7447 3 40,12.5 60,20

The order goes to `sightlink/@v1/<fleet>/vehicle/<id>/order`, signed with that vehicle's order
key (derived from the master key); the vehicle checks it, acks it before arming, drives it and
reports its progress, which `FleetClient.send_order` follows until the final status.
"""

import argparse
import asyncio
import json

from comms.auth import load_key
from comms.fleet import fleet_client
from comms.zenoh_transport import ZenohSettings


async def main(settings: ZenohSettings, fleet: str, key: bytes, vehicle: int,
               waypoints: list[tuple[float, float]]) -> str:
    async with fleet_client(fleet, key, settings) as client:
        outcome = await client.send_order(vehicle, waypoints)
    print(json.dumps(outcome.to_json()))
    return outcome.status


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fleet", default="demo")
    parser.add_argument("--key-file", required=True, help="the fleet master key (hex)")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="a Zenoh endpoint of the fleet")
    parser.add_argument("vehicle", type=int)
    parser.add_argument("waypoints", nargs="+", help="X,Y in metres in the world's frame")
    args = parser.parse_args()
    points = [tuple(float(v) for v in w.split(",")) for w in args.waypoints]
    status = asyncio.run(main(ZenohSettings(connect=(args.connect,)), args.fleet, load_key(args.key_file),
                              args.vehicle, points))
    raise SystemExit(0 if status == "arrived" else 1)
