"""Watch a fleet: print every authenticated vehicle state and unit beacon as it arrives.

    python examples/watch_fleet.py --fleet demo --roster roster.json --authority authority.pub \
        --connect tcp/127.0.0.1:7447

A watcher holds no private key: it checks each frame against its signer's public key in the
roster, which it trusts because the authority signed it. Subscribe to
`sightlink/@v1/<fleet>/**`: `@v1` is a verbatim chunk, which no wildcard matches, so `**`
alone or `sightlink/**` hears nothing.
"""

import argparse
import time

import zenoh

from comms.auth import Verifier, load_public_key, load_roster
from comms.codec import Rejection
from comms.messages import UnitBeacon, VehicleState


def main(conf: zenoh.Config, fleet: str, roster_file: str, authority_file: str, duration: float) -> None:
    verifier = Verifier(load_roster(roster_file, load_public_key(authority_file), fleet))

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
    parser.add_argument("--roster", required=True, help="the fleet's signed roster.json (sightlink-gs fleet keys)")
    parser.add_argument("--authority", required=True, help="the authority's public key, authority.pub")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="a Zenoh endpoint of the fleet")
    parser.add_argument("--duration", type=float, default=1e9, help="seconds to watch (Ctrl-C ends it sooner)")
    args = parser.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", f'["{args.connect}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    main(conf, args.fleet, args.roster, args.authority, args.duration)
