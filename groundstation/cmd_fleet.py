"""`sightlink-gs fleet status|goto|keys`: watch the fleet, send signed orders, issue identities.

    sightlink-gs fleet keys --fleet demo --rovers 1,2,3 --units 101 --out keys/
    sightlink-gs fleet status --connect tcp/10.0.0.5:7447 --identity-file keys/gs-65280.key \
        --roster-file keys/roster.json --authority-file keys/authority.pub --fleet demo --once
    sightlink-gs fleet goto 3 40,12.5 --config gs.toml --json

`keys` issues the fleet's identities (`comms.auth`): the authority's key (`authority.key`,
kept by the operator, never on a vehicle; `--authority-file` reuses one), its public key
(`authority.pub`), one Ed25519 key per member (`rover-N.key`, `unit-N.key`, `gs-N.key`, mode
0600) and the roster signed by the authority (`roster.json`). Each member gets its own key
file, `roster.json` and `authority.pub`. Revoking a member: `--from keys/roster.json` with
the members that stay (they keep their keys) and the same `--authority-file`: the new roster
has a higher version, and a daemon that has seen it refuses the old one; a running daemon
takes it on SIGHUP (`systemctl reload`), after it is installed over its roster file. Existing files are
never overwritten; `--out` is created if missing.

The ground station signs as itself: `--identity-file`, `--roster-file`, `--authority-file`
(or, bench only, the fleet master key `--key-file`, from which every member's key is
derived). Connection settings come from `--config` (a TOML file: `fleet`, `identity_file`,
`roster_file` and `authority_file`, or `key_file` / `key_hex`, `sender`, a `[zenoh]` table with `mode`,
`listen`, `connect` and optionally `tls_ca_file`, `tls_cert_file`, `tls_key_file`, as in the
rover's file, a `[roster]` table with `vehicles` and `units`, as in gs.toml, and for a
simulation the `[clock]` table its members share: `speedup`, `origin_unix`), overridden
by flags; frames and order expiries are stamped in that clock. The order flow itself is `comms.fleet.FleetClient`.

`status` also shows every vehicle's latest authenticated validity report (Algorithm 4's
published decision, `comms.messages.ValidityReport`). A report names the missing members as a
bitmap over the fleet roster; with a roster (`--roster-vehicles`/`--roster-units` or
`[roster]`) their ids are shown and reports on another roster are dropped, without one only
how many are missing.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import ipaddress
import json
import os
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from comms.auth import (
    Credentials, Member, Role, issue, load_key, load_roster, parse_key, private_key,
)
from comms.clock import FleetClock, WallClock, clock_from_table
from comms.codec import MAX_PARTS, WAYPOINTS_PER_PART
from comms.fleet import GROUND_STATION_ID, OrderOutcome, fleet_client, state_json
from comms.messages import Link, ValidityReport, VehicleState
from comms.protocol import Roster
from comms.transport import FleetKeys
from comms.zenoh_transport import TlsSettings, ZenohSettings, endpoints
from groundstation.args import count, floats, positive
from planning import inputs
from planning.errors import SightlinkError

#: most waypoints one order carries (its parts are numbered in one byte)
MAX_WAYPOINTS = MAX_PARTS * WAYPOINTS_PER_PART
#: longest wait or expiry a flag accepts, in seconds (a day)
MAX_SECONDS = 86_400.0
_HOST = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,62})(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,62}))*$")


@dataclass(frozen=True)
class Connection:
    fleet: str
    key: Credentials
    zenoh: ZenohSettings
    sender: int
    roster: Roster | None = None
    #: the fleet's clock (the config's `[clock]` table: a simulation's speed-up and origin)
    clock: FleetClock = field(default_factory=WallClock)


def register(subparsers) -> None:
    p = subparsers.add_parser("fleet", help="fleet status and signed go-to orders (Zenoh)",
                              description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="fleet_command", required=True, parser_class=type(p))

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", help="ground-station TOML file (fleet, key_file, sender, [zenoh])")
    common.add_argument("--fleet", help="fleet name (key expressions sightlink/@v1/<fleet>/...)")
    common.add_argument("--identity-file", help="this ground station's own key file (sightlink-gs fleet keys)")
    common.add_argument("--roster-file", help="the fleet's signed roster (roster.json)")
    common.add_argument("--authority-file", help="the fleet authority's public key (authority.pub)")
    common.add_argument("--key-file", help="bench only: the fleet master key file (hex, mode 0600)")
    common.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable, or comma-separated)")
    common.add_argument("--listen", action="append", metavar="ENDPOINT", help="zenoh endpoint to listen on")
    common.add_argument("--sender", type=count(0, 0xFFFF), help=f"this ground station's id (default {GROUND_STATION_ID})")
    common.add_argument("--json", action="store_true", help="print JSON instead of text")

    st = sub.add_parser("status", parents=[common], help="table of the vehicles heard on Zenoh")
    when = st.add_mutually_exclusive_group()
    when.add_argument("--once", action="store_true", help="listen 2 s, print one table, exit")
    when.add_argument("--duration", type=seconds, metavar="S", help="listen S seconds, print one table, exit")
    st.add_argument("--via-service", action="store_true",
                    help="ask the ground-station service (sightlink-gs serve) for its picture instead of listening")
    st.add_argument("--station", type=count(0xFF00, 0xFFFE), default=GROUND_STATION_ID,
                    help="the service's station id (65280)")
    st.add_argument("--roster-vehicles", type=id_list, metavar="IDS",
                    help="the fleet roster's vehicles, e.g. 1,2,3: validity reports then name the missing ids "
                         "(default: [roster] of --config)")
    st.add_argument("--roster-units", type=id_list, metavar="IDS", help="the fleet roster's units, e.g. 101,102")
    st.set_defaults(handler=_status)

    go = sub.add_parser("goto", parents=[common], help="send VEHICLE a signed order through waypoints X,Y ...",
                        description="Send a signed relocation order and print its outcome. "
                                    "Use `--` before waypoints with a negative x.")
    go.add_argument("vehicle", type=count(0, 0xFFFF), help="vehicle id")
    go.add_argument("waypoints", type=waypoint, nargs="+", metavar="X,Y", help="waypoint(s), metres, local frame")
    go.add_argument("--expiry", type=seconds, default=30.0, metavar="S", help="order void after S seconds (30)")
    go.add_argument("--reply-timeout", type=seconds, default=15.0, metavar="S",
                    help="wait S s for the vehicle to take the order (15; arming can take a while)")
    go.add_argument("--timeout", type=seconds, default=300.0, metavar="S", help="wait S s for arrival (300)")
    go.add_argument("--no-wait", action="store_true", help="return once the vehicle has accepted the order")
    go.set_defaults(handler=_goto)

    ks = sub.add_parser("keys", help="issue the fleet's identities and its signed roster",
                        description="Issue the authority key, one Ed25519 identity per member and the roster "
                                    "signed by the authority, into --out (created if missing; existing files "
                                    "are never overwritten).")
    ks.add_argument("--fleet", required=True, help="fleet name")
    ks.add_argument("--rovers", type=id_list, required=True, metavar="IDS", help="rover ids, e.g. 1,2,3")
    ks.add_argument("--units", type=id_list, default=(), metavar="IDS", help="unit ids, e.g. 101,102")
    ks.add_argument("--stations", type=station_list, default=(GROUND_STATION_ID,), metavar="IDS",
                    help=f"ground-station ids, from {GROUND_STATION_ID} (default {GROUND_STATION_ID})")
    ks.add_argument("--authority-file", help="the authority's secret key to sign with (default: a new one, "
                                             "written to OUT/authority.key)")
    ks.add_argument("--from", dest="previous", metavar="ROSTER",
                    help="the roster this one replaces: its members keep their keys, the version goes up "
                         "(revoke a member by leaving it out)")
    ks.add_argument("--version", type=count(0, 2**31), help="roster version (default 1, or --from's + 1)")
    ks.add_argument("--out", required=True, help="directory to write the files into")
    ks.set_defaults(handler=_keys)


def seconds(text: str) -> float:
    """A duration in seconds, > 0 and at most a day."""
    value = positive(text)
    if value > MAX_SECONDS:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_SECONDS:g} s, got {text}")
    return value


def id_list(text: str) -> tuple[int, ...]:
    """Comma-separated member ids in 0..65279 (an empty text is no ids)."""
    parse = count(0, 0xFEFF)
    return tuple(parse(part.strip()) for part in text.split(",") if part.strip())


def station_list(text: str) -> tuple[int, ...]:
    """Comma-separated ground-station ids in 65280..65534."""
    parse = count(0xFF00, 0xFFFE)
    return tuple(parse(part.strip()) for part in text.split(",") if part.strip())


def waypoint(text: str) -> tuple[float, float]:
    """`X,Y` in metres of the local frame, within ±1e7 m (orders carry 32-bit floats)."""
    x, y = floats(2, 2, "X,Y")(text)
    if max(abs(x), abs(y)) > 1e7:
        raise argparse.ArgumentTypeError(f"waypoint {text} is more than 10,000 km from the origin")
    return x, y


def check_endpoint(text: str, *, listen: bool, where: str) -> str:
    """A zenoh endpoint `proto/host:port`, checked before any session is opened."""
    if not isinstance(text, str) or len(text) > 300:
        raise SightlinkError(f"{where}: an endpoint must be text like tcp/127.0.0.1:7447")
    proto, _, address = text.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic", "ws") or not address:
        raise SightlinkError(f"{where}: endpoint {text!r} must look like tcp/HOST:PORT")
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not (0 if listen else 1) <= int(port) <= 65535:
        raise SightlinkError(f"{where}: endpoint {text!r} needs a port in {0 if listen else 1}..65535")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise SightlinkError(f"{where}: endpoint {text!r} has a malformed IPv6 address") from None
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise SightlinkError(f"{where}: endpoint {text!r} has a malformed IPv4 address") from None
    elif not _HOST.match(host):
        raise SightlinkError(f"{where}: endpoint {text!r} has a malformed host name")
    return text


def _endpoint_list(value, *, listen: bool, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v for v in value.split(",") if v.strip()]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise SightlinkError(f"{where} must be a list of endpoints such as [\"tcp/127.0.0.1:7447\"]")
    if len(value) > 64:
        raise SightlinkError(f"{where}: more than 64 endpoints")
    out = tuple(check_endpoint(v, listen=listen, where=where) for v in endpoints(value))
    if listen:
        for v in out:
            _can_bind(v, where)
    return out


def _can_bind(endpoint: str, where: str) -> None:
    """A listen endpoint must name an address of this machine: try it (on any free port)."""
    import socket

    host = endpoint.partition("/")[2].rpartition(":")[0].strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as sock:
            sock.bind((host, 0))
    except OSError as exc:
        raise SightlinkError(f"{where}: cannot listen on {endpoint} ({exc.strerror or exc})") from None


def read_key(path: str | os.PathLike) -> bytes:
    """The fleet master key file: hex, read through planning.inputs; refused when group or
    others may read it (`comms.auth.load_key`)."""
    return load_key(path, "fleet master key file")


def connection(args: argparse.Namespace) -> Connection:
    """Settings from --config, overridden by flags; every value checked before any connection."""
    conf: dict = {}
    base = Path.cwd()
    where = "--config"
    if args.config:
        path = Path(args.config)
        where = str(path)
        conf = inputs.read_toml(path, what="ground-station config", max_bytes=1 << 20)
        base = path.parent
        unknown = set(conf) - {"fleet", "key_file", "key_hex", "sender", "zenoh", "roster", "clock", *_IDENTITY_FILES}
        if unknown:
            raise SightlinkError(f"{path}: unknown key(s) {', '.join(sorted(unknown))[:200]}")
    zconf = conf.get("zenoh", {})
    tls_keys = ("tls_ca_file", "tls_cert_file", "tls_key_file")
    if not isinstance(zconf, dict) or set(zconf) - {"mode", "listen", "connect", *tls_keys}:
        raise SightlinkError(f"{where}: [zenoh] takes mode, listen, connect, tls_ca_file, tls_cert_file "
                             f"and tls_key_file")
    if "mode" in zconf and zconf["mode"] not in ("peer", "client"):
        raise SightlinkError(f"{where}: zenoh mode must be 'peer' or 'client'")
    for key_name, kind in (("fleet", str), ("key_file", str), ("key_hex", str), ("sender", int),
                           *((k, str) for k in _IDENTITY_FILES)):
        if key_name in conf and (not isinstance(conf[key_name], kind) or isinstance(conf[key_name], bool)):
            raise SightlinkError(f"{where}: {key_name} must be {'text' if kind is str else 'a whole number'}")
    connect = (_endpoint_list(",".join(args.connect), listen=False, where="--connect") if args.connect
               else _endpoint_list(zconf.get("connect", []), listen=False, where=f"{where}: zenoh.connect"))
    listen = (_endpoint_list(",".join(args.listen), listen=True, where="--listen") if args.listen
              else _endpoint_list(zconf.get("listen", []), listen=True, where=f"{where}: zenoh.listen"))
    if len(getattr(args, "waypoints", None) or ()) > MAX_WAYPOINTS:
        raise SightlinkError(f"at most {MAX_WAYPOINTS} waypoints fit one order, got {len(args.waypoints)}")
    fleet = args.fleet or conf.get("fleet")
    if not fleet:
        raise SightlinkError("no fleet name: pass --fleet or set fleet in --config")
    FleetKeys(str(fleet))
    sender = args.sender if args.sender is not None else conf.get("sender", GROUND_STATION_ID)
    if not isinstance(sender, int) or isinstance(sender, bool) or not 0 <= sender <= 0xFFFF:
        raise SightlinkError(f"sender id must be in 0..65535, got {sender!r}")
    key = _credentials(args, conf, base, where, int(sender), str(fleet))
    tls = None
    if any(k in zconf for k in tls_keys):
        if not all(k in zconf for k in tls_keys):
            raise SightlinkError(f"{where}: [zenoh] tls_ca_file, tls_cert_file and tls_key_file go together")
        if not all(isinstance(zconf[k], str) for k in tls_keys):
            raise SightlinkError(f"{where}: zenoh TLS files must be paths (text)")
        tls = TlsSettings(*(str(Path(zconf[k]) if Path(zconf[k]).is_absolute() else base / zconf[k])
                            for k in tls_keys))
    clock = clock_from_table(conf.get("clock"), lambda name, message: SightlinkError(f"{where}: {name}: {message}"))
    settings = ZenohSettings(listen=listen, connect=connect, mode=zconf.get("mode", "peer"), tls=tls)
    return Connection(str(fleet), key, settings, sender, _roster(args, conf.get("roster"), where), clock)


_IDENTITY_FILES = ("identity_file", "roster_file", "authority_file")


def _credentials(args: argparse.Namespace, conf: dict, base: Path, where: str, sender: int,
                 fleet: str) -> Credentials:
    """The ground station's identity from flags, else --config, else (bench) a master key."""
    flags = [getattr(args, k) for k in _IDENTITY_FILES]
    if any(flags):
        if not all(flags):
            raise SightlinkError("--identity-file, --roster-file and --authority-file go together")
        return Credentials.from_files(sender, *flags, fleet=fleet, role=Role.GROUND_STATION)
    if not args.key_file and any(k in conf for k in _IDENTITY_FILES):
        if not all(k in conf for k in _IDENTITY_FILES):
            raise SightlinkError(f"{where}: identity_file, roster_file and authority_file go together")
        paths = [Path(conf[k]) if Path(conf[k]).is_absolute() else base / conf[k] for k in _IDENTITY_FILES]
        return Credentials.from_files(sender, *paths, fleet=fleet, role=Role.GROUND_STATION)
    if args.key_file:
        master = read_key(args.key_file)
    elif "key_file" in conf:
        key_path = Path(conf["key_file"])
        master = read_key(key_path if key_path.is_absolute() else base / key_path)
    elif "key_hex" in conf:
        master = parse_key(str(conf["key_hex"]), "key_hex")
    elif os.environ.get("SIGHTLINK_FLEET_KEY"):
        master = parse_key(os.environ["SIGHTLINK_FLEET_KEY"], "SIGHTLINK_FLEET_KEY")
    else:
        raise SightlinkError("no identity: pass --identity-file, --roster-file and --authority-file (from "
                             "sightlink-gs fleet keys), set them in --config, or (bench) --key-file")
    return Credentials.from_secret(master, sender)


def _roster(args: argparse.Namespace, table, where: str) -> Roster | None:
    """The fleet roster from --roster-vehicles/--roster-units, else from [roster]; None without."""
    vehicles, units = getattr(args, "roster_vehicles", None), getattr(args, "roster_units", None)
    if vehicles is None and units is None:
        if table is None:
            return None
        if not isinstance(table, dict) or set(table) - {"vehicles", "units"}:
            raise SightlinkError(f"{where}: [roster] takes vehicles and units (lists of ids)")
        for kind in ("vehicles", "units"):
            items = table.get(kind, [])
            if not isinstance(items, list) or not all(isinstance(i, int) and not isinstance(i, bool)
                                                      and 0 <= i <= 0xFEFF for i in items):
                raise SightlinkError(f"{where}: roster.{kind} must be a list of ids in 0..65279")
        vehicles, units, where = tuple(table.get("vehicles", [])), tuple(table.get("units", [])), f"{where}: roster"
    else:
        where = "--roster-vehicles/--roster-units"
    if not vehicles:
        raise SightlinkError(f"{where}: a roster needs at least one vehicle")
    try:
        return Roster(tuple(vehicles), tuple(units or ()))
    except ValueError as exc:
        raise SightlinkError(f"{where}: {exc}") from None


# --------------------------------------------------------------------------- status
def _status(args: argparse.Namespace) -> int:
    conn = connection(args)
    if args.via_service:
        from groundstation.serve import print_status
        return print_status(conn, args.station, args.json)
    duration = 2.0 if args.once else args.duration
    # Ctrl-C, the way out of the live table, ends it as it ends every command: exit 130
    return asyncio.run(_watch(conn, duration, args.json))


async def _watch(conn: Connection, duration: float | None, as_json: bool) -> int:
    heard: dict[int, tuple[VehicleState, float]] = {}
    reports: dict[int, tuple[ValidityReport, float]] = {}
    drops: Counter = Counter()

    def on_state(state: VehicleState) -> None:
        heard[state.vehicle_id] = (state, time.monotonic())

    def on_report(report: ValidityReport) -> None:
        if conn.roster is not None and (report.roster_digest != conn.roster.digest
                                        or conn.roster.ids(report.missing) is None):
            drops["report: another roster"] += 1
            return
        reports[report.initiator] = (report, time.monotonic())

    async with fleet_client(conn.fleet, conn.key, conn.zenoh, conn.sender, clock=conn.clock) as client:
        listen = functools.partial(client.collect_states, on_state=on_state, on_report=on_report, drops=drops)
        if duration is not None:
            await listen(duration)
            _print_status(heard, reports, drops, as_json, conn)
            return 0
        live = sys.stdout.isatty() and not as_json
        while True:  # until Ctrl-C
            await listen(1.0)
            if live:
                sys.stdout.write("\x1b[H\x1b[2J")
            _print_status(heard, reports, drops, as_json, conn)
            sys.stdout.flush()


def report_json(report: ValidityReport, roster: Roster | None, age_s: float) -> dict:
    """One vehicle's validity report for `status --json`: with a roster the missing ids,
    without one (None) only how many the bitmap names."""
    missing = roster.ids(report.missing) if roster is not None else None
    return {"vehicle_id": report.initiator, "round_id": report.round_id, "valid": report.valid,
            "roster_digest": report.roster_digest,
            "missing": sum(bin(b).count("1") for b in report.missing),
            "missing_vehicles": None if missing is None else sorted(m for m in missing if m in roster.vehicles),
            "missing_units": None if missing is None else sorted(m for m in missing if m in roster.units),
            "messages": report.messages, "bytes": report.bytes_sent, "duration_ms": report.duration_ms,
            "age_s": round(age_s, 3)}


def _print_status(heard: dict[int, tuple[VehicleState, float]], reports: dict[int, tuple[ValidityReport, float]],
                  drops: Counter, as_json: bool, conn: Connection) -> None:
    now = time.monotonic()
    rows = [(s, now - t) for _, (s, t) in sorted(heard.items())]
    validity = [report_json(r, conn.roster, now - t) for _, (r, t) in sorted(reports.items())]
    if as_json:
        vehicles = [{**state_json(s), "age_s": round(age, 3)} for s, age in rows]
        print(json.dumps({"fleet": conn.fleet, "vehicles": vehicles, "validity_reports": validity,
                          "drops": dict(sorted(drops.items()))}))
        return
    print(f"fleet {conn.fleet}: {len(rows)} vehicle(s)")
    header = f"{'id':>5} {'mode':<7} {'armed':<5} {'x':>9} {'y':>9} {'yaw':>6} {'pos_age':>7} {'batt':>5} " \
             f"{'links':<18} {'order':>10} {'lost':>4} {'rej':>5} {'age':>5}"
    print(header)

    def num(v: float | None, width: int, digits: int) -> str:
        return f"{'-':>{width}}" if v is None else f"{v:>{width}.{digits}f}"

    for s, age in rows:
        links = ",".join(link.name.lower() for link in Link if link and link in s.links) or "-"
        batt = "-" if s.battery_pct is None else f"{s.battery_pct}%"
        order = str(s.order_id) if s.order_id else "-"
        armed = "?" if s.armed is None else ("yes" if s.armed else "no")
        print(f"{s.vehicle_id:>5} {s.mode.name:<7} {armed:<5} {num(s.x, 9, 2)} {num(s.y, 9, 2)} "
              f"{num(s.yaw_deg, 6, 1)} {num(s.position_age_s, 7, 1)} {batt:>5} {links:<18} {order:>10} "
              f"{s.autopilot_link_losses:>4} {s.rejected:>5} {age:>5.1f}")
    _print_validity(validity, conn.roster)
    if drops:
        print("dropped: " + ", ".join(f"{reason} {n}" for reason, n in sorted(drops.items())))


def _print_validity(validity: list[dict], roster: Roster | None) -> None:
    if roster is None:
        where = "no roster: missing members counted (give --roster-vehicles/--roster-units)"
    else:
        where = f"roster of {len(roster.vehicles)} vehicle(s), {len(roster.units)} unit(s)"
    print(f"validity: {len(validity)} vehicle(s) reporting ({where})")
    if not validity:
        return
    print(f"{'id':>5} {'valid':<7} {'round':>8} {'missing':<28} {'msgs':>5} {'bytes':>6} {'dur_ms':>6} {'age':>5}")
    for v in validity:
        if v["missing_vehicles"] is None:
            missing = f"{v['missing']} member(s)" if v["missing"] else "-"
        else:
            parts = [f"vehicles {','.join(map(str, v['missing_vehicles']))}" if v["missing_vehicles"] else "",
                     f"units {','.join(map(str, v['missing_units']))}" if v["missing_units"] else ""]
            missing = " ".join(p for p in parts if p) or "-"
        print(f"{v['vehicle_id']:>5} {'valid' if v['valid'] else 'INVALID':<7} {v['round_id']:08x} {missing:<28} "
              f"{v['messages']:>5} {v['bytes']:>6} {v['duration_ms']:>6} {v['age_s']:>5.1f}")


# --------------------------------------------------------------------------- goto
def _goto(args: argparse.Namespace) -> int:
    conn = connection(args)
    outcome = asyncio.run(_send(conn, args))
    if args.json:
        print(json.dumps(outcome.to_json()))
    else:
        print(describe(outcome))
    return 0 if outcome.status in ("arrived", "accepted") else 1


async def _send(conn: Connection, args: argparse.Namespace) -> OrderOutcome:
    def on_progress(p) -> None:
        if not args.json and sys.stderr.isatty():
            print(f"  {p.status.name.lower()}: {p.reached}/{p.total} waypoints, {p.remaining_m:.1f} m to go",
                  file=sys.stderr)

    async with fleet_client(conn.fleet, conn.key, conn.zenoh, conn.sender, clock=conn.clock) as client:
        return await client.send_order(args.vehicle, args.waypoints, expiry_s=args.expiry,
                                       reply_timeout=args.reply_timeout, wait=not args.no_wait,
                                       arrive_timeout=args.timeout, on_progress=on_progress)


# --------------------------------------------------------------------------- keys
def _keys(args: argparse.Namespace) -> int:
    FleetKeys(args.fleet)
    members: dict[int, Role] = {}
    for ids, role, lo, hi in ((args.rovers, Role.ROVER, 1, 0xFEFF), (args.units, Role.UNIT, 1, 0xFEFF),
                              (args.stations, Role.GROUND_STATION, 0xFF00, 0xFFFE)):
        for i in ids:
            if not lo <= i <= hi:
                raise SightlinkError(f"{role.value} id {i} must be in {lo}..{hi}")
            if i in members:
                raise SightlinkError(f"id {i} given twice (a member has one role)")
            members[i] = role
    out = Path(args.out)
    authority = None
    if args.authority_file:
        authority = private_key(load_key(args.authority_file, "authority key file"),
                                f"authority key file {args.authority_file}")
    kept: dict[int, Member] = {}
    version = 1
    if args.previous:
        if authority is None:
            raise SightlinkError("--from needs --authority-file: the new roster is signed by the same authority")
        old = load_roster(args.previous, authority.public_key(), args.fleet)
        kept = {i: m for i, m in old.members.items() if i in members and m.role == members[i]}
        version = old.version + 1
    if args.version is not None:
        version = args.version
    issue(args.fleet, members, out, authority, kept.values(), version)
    fresh = set(members) - set(kept)
    new_authority = authority is None
    revoked = sorted(set(old.members) - set(members)) if args.previous else []
    print(f"fleet {args.fleet}: roster version {version} with {len(members)} member(s) in {out / 'roster.json'}; "
          f"{len(fresh)} new identit{'y' if len(fresh) == 1 else 'ies'} (mode 0600)"
          + (f"; revoked {revoked}" if revoked else "")
          + (f"; keep {out / 'authority.key'} off every vehicle" if new_authority else ""))
    return 0


def describe(o: OrderOutcome) -> str:
    """One line for an outcome."""
    head = f"vehicle {o.vehicle_id} order {o.order_id}: {o.status}"
    if o.status == "refused":
        return f"{head} ({o.reason}, index {o.index})"
    if o.status == "dropped":
        return f"{head} by the vehicle ({o.reason}; check the identities, the roster and the clocks)"
    if o.status == "no_reply":
        return f"{head} (nobody answered on the vehicle's order key within the timeout)"
    where = f" at ({o.state.x:.2f}, {o.state.y:.2f})" if o.state is not None and o.state.x is not None else ""
    return f"{head}{where}, {o.reached}/{o.total} waypoints, {o.elapsed_s:.1f} s"
