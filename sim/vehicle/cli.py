"""`sightlink-sim vehicle`: the command line of the rover simulator."""

from __future__ import annotations

import argparse
import math
import signal

from groundstation.args import floats, positive
from planning.errors import SightlinkError
from planning.world import Origin
from sim.vehicle.body import VehicleParams
from sim.vehicle.common import log
from sim.vehicle.core import RoverSim

#: fastest simulated time accepted, simulated seconds per second
MAX_SPEEDUP = 1000.0


def register(subparsers) -> None:
    p = subparsers.add_parser("vehicle", help="run a MAVLink 2 rover simulator",
                              description=__doc__.splitlines()[0])
    p.add_argument("--home", type=floats(2, 3, "LAT,LON[,ALT]"), required=True,
                   help="home position LAT,LON[,ALT] in degrees and metres")
    p.add_argument("--listen", action="append", default=[], metavar="tcp:127.0.0.1:PORT",
                   help="endpoint to serve (repeatable; udp:127.0.0.1:PORT too; port 0 = any)")
    p.add_argument("--listen-fd", action="append", type=int, default=[], metavar="FD",
                   help="serve an inherited TCP socket already listening on loopback (repeatable)")
    p.add_argument("--one-client", action="store_true",
                   help="serve one client at a time on each TCP port, as ArduPilot SITL's serial "
                        "ports (the next one waits, connected but unserved)")
    p.add_argument("--speedup", type=positive, default=1.0, help="simulated seconds per second")
    facing = p.add_mutually_exclusive_group()
    facing.add_argument("--yaw", type=float, default=None, metavar="DEG",
                        help="initial ENU yaw, degrees counter-clockwise from east, as every other command "
                             "(default 90: facing north)")
    facing.add_argument("--heading", type=float, default=None, metavar="DEG",
                        help="deprecated: initial compass heading, degrees clockwise from north (use --yaw)")
    p.add_argument("--max-speed", type=positive, default=VehicleParams.max_speed, help="m/s")
    p.add_argument("--max-turn-rate", type=positive, default=VehicleParams.max_turn_rate,
                   help="deg/s")
    p.add_argument("--wp-radius", type=positive, default=VehicleParams.wp_radius,
                   help="initial WP_RADIUS: GUIDED and AUTO count a target reached within it, m")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (1-250)")
    p.add_argument("--drop-rate", type=float, default=0.0,
                   help="probability of dropping each mission-protocol message")
    p.add_argument("--seed", type=int, default=0, help="seed for --drop-rate")
    p.add_argument("--arm-delay", type=float, default=0.0,
                   help="simulated seconds before arming is allowed (like a GPS warm-up)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set an autopilot parameter at start (repeatable)")
    p.add_argument("--battery", type=float, default=100.0, help="initial battery charge, %%")
    p.add_argument("--state", metavar="FILE",
                   help="keep parameters, signing key, fence and mission in FILE across restarts, "
                        "as the autopilot's storage does")
    p.add_argument("--boot-time", type=float, default=1.0,
                   help="simulated seconds in INITIALISING (mode 16) before MANUAL")
    p.set_defaults(handler=run_vehicle)


def run_vehicle(args: argparse.Namespace) -> int:
    if not args.listen and not args.listen_fd:
        raise SightlinkError("give at least one --listen or --listen-fd")
    home = tuple(args.home) + ((0.0,) if len(args.home) == 2 else ())
    Origin(*home)  # validates the home position
    if not 0.0 <= args.drop_rate < 1.0:
        raise SightlinkError(f"--drop-rate must be in [0, 1), got {args.drop_rate}")
    if not 1 <= args.sysid <= 250:
        raise SightlinkError(f"--sysid must be 1..250, got {args.sysid}")
    if not 0.0 <= args.battery <= 100.0:
        raise SightlinkError(f"--battery must be 0..100, got {args.battery}")
    for flag, value in (("--yaw", args.yaw), ("--heading", args.heading), ("--arm-delay", args.arm_delay)):
        if value is not None and not math.isfinite(value):
            raise SightlinkError(f"{flag} must be a finite number, got {value}")
    if args.heading is not None:
        log.warning("--heading is a compass heading (clockwise from north) and deprecated; "
                    "--yaw %g is the same in ENU yaw", (90.0 - args.heading) % 360.0)
        heading = args.heading
    else:
        heading = 90.0 - (90.0 if args.yaw is None else args.yaw)  # the simulator's body keeps a compass heading
    # bounds a real rover and a real run stay within; beyond them a step would never end
    # (with --speedup 1e308 one tick is some 1e307 steps of 20 ms) or the model means nothing
    for flag, value, lo, hi in (("--speedup", args.speedup, 0.0, MAX_SPEEDUP),
                                ("--max-speed", args.max_speed, 0.0, 100.0),
                                ("--max-turn-rate", args.max_turn_rate, 0.0, 3600.0),
                                ("--wp-radius", args.wp_radius, 0.0, 1000.0),
                                ("--arm-delay", args.arm_delay, 0.0, 86400.0)):
        if not lo <= value <= hi:
            raise SightlinkError(f"{flag} must be in [{lo:g}, {hi:g}], got {value:g}")
    params = VehicleParams(max_speed=args.max_speed, max_turn_rate=args.max_turn_rate,
                           wp_radius=args.wp_radius)
    if not math.isfinite(args.boot_time) or args.boot_time < 0:
        raise SightlinkError(f"--boot-time must be a finite number >= 0, got {args.boot_time}")
    values = {}
    for text in args.param:
        name, sep, value = text.partition("=")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not math.isfinite(values.get(name.strip(), math.nan)):
            raise SightlinkError(f"--param must be NAME=NUMBER, got {text!r}")
    sim = RoverSim(home, heading=heading, speedup=args.speedup, params=params,
                   sysid=args.sysid, drop_rate=args.drop_rate, seed=args.seed,
                   arm_delay=args.arm_delay, battery=args.battery, boot_time=args.boot_time,
                   param_values=values, state_path=args.state, one_client=args.one_client)
    try:
        for spec in args.listen:
            print(f"listening {sim.listen(spec)}", flush=True)
        for fd in args.listen_fd:
            print(f"listening {sim.listen_fd(fd)}", flush=True)
        signal.signal(signal.SIGTERM, sim.stop)
        signal.signal(signal.SIGINT, sim.stop)
        sim.run()
    finally:
        sim.close()
    log.info("stopped; %d mission messages dropped", sim.dropped)
    return 0
