"""`sightlink-gs serve`: the ground-station service — the fleet's picture, and placements on demand.

    sightlink-gs serve --config /etc/sightlink/gs.toml

One asyncio loop, run by systemd (`systemd/sightlink-gs.service`, Type=notify, watchdog):

- keeps the latest authenticated state of every vehicle (`FleetKeys.state`), beacon of every
  unit (`FleetKeys.beacon`), validity report (`FleetKeys.validity_report`) and auction award
  (`FleetKeys.auction_news`) of the roster, and answers status requests on its own key
  `FleetKeys.gs_status(station_id)` with that picture (`comms.station`; `sightlink-gs fleet
  status --via-service` prints it);
- steps in when the fleet cannot repair itself: on an `AuctionAward` of kind GROUND_STATION
  (the auction found no rover that can help, `comms.auction`), or when units stay missing
  from the validity reports for `hold_off_s` with no rover awarded their repair. It then
  computes a placement with Algorithm 6 for the units in service and matches the vehicles to
  its points (`planning.dispatch`), and sends each moving vehicle a signed order through
  `comms.fleet.FleetClient`, the path `sightlink-gs fleet goto` takes;
- publishes every decision (event, inputs, placement, orders, outcome) as authenticated
  JSON on `FleetKeys.gs_decisions(station_id)`.

Transports come and go (Zenoh reconnects its endpoints, the XBee port is reopened): a
failed publish or order is recorded in the decision, never fatal. SIGTERM/SIGINT end the
loop, close the transports and exit 0. Bad configuration: one line on stderr, exit 2
(`--check` validates and exits). Every key of the configuration is described in
`systemd/gs.example.toml`.

The rooms: `config` (the gs.toml dataclasses, schema, loading and checks), `service` (the
`GroundStation` loop: subscriptions, decisions, placement, orders; `main`), `status` (the
picture a status request is answered with, and `fleet status --via-service`). The names
callers use are re-exported here.
"""

from __future__ import annotations

import argparse
import asyncio

from groundstation.serve.config import DEFAULT_PATH, POLICIES, Limits, ServeConfig, config_text, load_config, parse_config
from groundstation.serve.service import GroundStation, main
from groundstation.serve.status import answer, picture, print_status
from planning.errors import SightlinkError

__all__ = ["DEFAULT_PATH", "POLICIES", "GroundStation", "Limits", "ServeConfig", "answer", "config_text",
           "load_config", "main", "parse_config", "picture", "print_status", "register"]


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="ground-station service: fleet status, placements when the fleet asks",
                              description=__doc__.splitlines()[0])
    p.add_argument("--config", default=DEFAULT_PATH, help=f"service TOML file (default {DEFAULT_PATH})")
    p.add_argument("--check", action="store_true", help="validate the configuration and the world, then exit")
    p.add_argument("--foxglove", type=int, metavar="PORT",
                   help="serve a live Foxglove view of the fleet on ws://HOST:PORT (see README: Foxglove)")
    p.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address of the live view (default 127.0.0.1, loopback only)")
    p.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    from planning.loaders import load_world
    config = load_config(args.config)
    world = load_world(config.world)
    if args.check:
        print(f"{config.source}: fleet {config.fleet}, station {config.station_id}, world {world.name}, "
              f"{len(config.vehicles)} vehicle(s), {len(config.units)} unit(s)")
        return 0
    if args.foxglove is not None and not 0 < args.foxglove < 65536:
        raise SightlinkError(f"--foxglove must be a TCP port in 1..65535, got {args.foxglove}")
    return asyncio.run(main(config, world, foxglove=args.foxglove, foxglove_host=args.foxglove_host))
