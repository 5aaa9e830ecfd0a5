"""Watch a fleet: print every authenticated vehicle state and unit beacon as it arrives.

    python examples/watch_fleet.py --fleet demo --key-file master.key --connect tcp/127.0.0.1:7447

Subscribe to `sightlink/@v1/<fleet>/**`: `@v1` is a verbatim chunk, which no wildcard matches,
so `**` alone or `sightlink/**` hears nothing.
"""

import argparse
import time

import zenoh

from comms.auth import Verifier, fleet_key, load_key
from comms.codec import Rejection
from comms.messages import UnitBeacon, VehicleState


def main(conf: zenoh.Config, fleet: str, key: bytes, duration: float) -> None:
    verifier = Verifier(fleet_key(key))  # states and beacons are signed with the fleet key

    def on_sample(sample: zenoh.Sample) -> None:
        frame = verifier.decode(sample.payload.to_bytes())
        if not isinstance(frame, Rejection) and isinstance(frame.message, (VehicleState, UnitBeacon)):
            print(f"{sample.key_expr} {frame.message}", flush=True)

    with zenoh.open(conf) as session:
        session.declare_subscriber(f"sightlink/@v1/{fleet}/**", on_sample)
        time.sleep(duration)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fleet", default="demo")
    parser.add_argument("--key-file", required=True, help="the fleet master key (hex)")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="a Zenoh endpoint of the fleet")
    parser.add_argument("--duration", type=float, default=1e9, help="seconds to watch (Ctrl-C ends it sooner)")
    args = parser.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", f'["{args.connect}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    main(conf, args.fleet, load_key(args.key_file), args.duration)
