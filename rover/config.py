"""The rover daemon's configuration: one TOML file (`/etc/sightlink/rover.toml`), validated.

Every key is documented in `systemd/rover.example.toml`. Loading reads the file through
`planning.inputs` (a regular file, bounded size and nesting, finite numbers), checks types
and ranges, rejects unknown keys (a typo must not silently fall back to a default), reads
the key files (refused when group or others may read them), rejects combinations that
would let a refusal race a start, and reports the first problem as one `SightlinkError`
naming the file and the key. The world itself is loaded by the daemon.

Keys (`comms.auth`): in production a rover holds the fleet key and its own order key
(`fleet_key_file`, `order_key_file`, written by `sightlink-gs fleet keys`); `key_file` /
`key_hex` give the fleet master key instead, from which both are derived — for a bench or a
simulation only, since a rover holding the master key could move every vehicle.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from comms.auth import fleet_key, load_key, order_key, parse_key
from comms.service import check_table as _check_table
from comms.service import strings as _strings
from comms.transport import FleetKeys
from comms.zenoh_transport import TlsSettings, ZenohSettings, endpoints
from planning.errors import SightlinkError
from planning.inputs import read_toml

DEFAULT_PATH = "/etc/sightlink/rover.toml"
#: largest configuration file read
MAX_CONFIG_BYTES = 1 << 20


@dataclass(frozen=True)
class AutopilotConfig:
    address: str = "/dev/serial0"
    baud: int = 57600
    link_timeout_s: float = 3.0
    command_timeout_s: float = 1.0
    command_retries: int = 3
    arm: bool = True
    arm_retry_s: float = 10.0
    source_system: int = 255
    signing_key: bytes | None = field(default=None, repr=False)
    fence: bool = True


@dataclass(frozen=True)
class OrderConfig:
    arrival_tolerance_m: float = 2.0
    max_waypoints: int = 64
    method: str = "guided"
    progress_rate_hz: float = 1.0
    hold_on_arrival: bool = True
    start_timeout_s: float = 30.0
    clearance_m: float = 0.3
    speed_m_s: float = 1.0
    deadline_factor: float = 3.0
    deadline_margin_s: float = 15.0
    stall_timeout_s: float = 10.0
    stall_progress_m: float = 0.5
    position_max_age_s: float = 2.0
    max_expiry_s: float = 3600.0


@dataclass(frozen=True)
class RoverConfig:
    vehicle_id: int
    fleet: str
    world: str
    fleet_key: bytes = field(repr=False)
    order_key: bytes = field(repr=False)
    zenoh: ZenohSettings
    autopilot: AutopilotConfig = AutopilotConfig()
    orders: OrderConfig = OrderConfig()
    state_rate_hz: float = 2.0
    window_s: float = 30.0
    state_directory: str | None = None
    master_key_on_board: bool = False
    source: str = "<memory>"


_NUM = (int, float)
_SCHEMA: dict[str, dict[str, type | tuple[type, ...]]] = {
    "": {"vehicle_id": int, "fleet": str, "world": str, "state_rate_hz": _NUM, "state_directory": str},
    "security": {"key_file": str, "key_hex": str, "fleet_key_file": str, "order_key_file": str,
                 "window_s": _NUM},
    "autopilot": {"address": str, "baud": int, "link_timeout_s": _NUM, "command_timeout_s": _NUM,
                  "command_retries": int, "arm": bool, "arm_retry_s": _NUM, "source_system": int,
                  "signing_key_file": str, "fence": bool},
    "zenoh": {"mode": str, "listen": list, "connect": list, "tls_ca_file": str, "tls_cert_file": str,
              "tls_key_file": str},
    "orders": {"arrival_tolerance_m": _NUM, "max_waypoints": int, "method": str, "progress_rate_hz": _NUM,
               "hold_on_arrival": bool, "start_timeout_s": _NUM, "clearance_m": _NUM, "speed_m_s": _NUM,
               "deadline_factor": _NUM, "deadline_margin_s": _NUM, "stall_timeout_s": _NUM,
               "stall_progress_m": _NUM, "position_max_age_s": _NUM, "max_expiry_s": _NUM},
}


def load_config(path: str | os.PathLike = DEFAULT_PATH) -> RoverConfig:
    """Read and validate a rover configuration file."""
    p = Path(path)
    data = read_toml(p, what="rover configuration", max_bytes=MAX_CONFIG_BYTES)
    return parse_config(data, source=str(p), base=p.parent)


def parse_config(data: dict[str, Any], source: str = "<memory>", base: Path | None = None) -> RoverConfig:
    """Validate an already parsed TOML document (paths are relative to `base`)."""
    def fail(key: str, message: str) -> SightlinkError:
        return SightlinkError(f"{source}: {key}: {message}")

    def path_of(value: str, key: str) -> Path:
        # "$CREDENTIALS_DIRECTORY/fleet.key" under systemd's LoadCredential
        expanded = os.path.expandvars(value)
        if "$" in expanded:
            raise fail(key, f"{value!r} names an unset environment variable")
        p = Path(expanded)
        return p if p.is_absolute() or base is None else base / p

    def key_from(key: str, value: str) -> bytes:
        try:
            return load_key(path_of(value, key))
        except SightlinkError as exc:
            raise fail(key, str(exc)) from None

    _check_schema(data, fail)
    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    sec, ap, zn, od = (data.get(s, {}) for s in ("security", "autopilot", "zenoh", "orders"))

    for name in ("vehicle_id", "fleet", "world"):
        if name not in top:
            raise fail(name, "missing (required)")
    vehicle_id = top["vehicle_id"]
    if not 1 <= vehicle_id <= 0xFEFF:
        raise fail("vehicle_id", f"must be in 1..{0xFEFF} (ids from 0xFF00 are ground stations), got {vehicle_id}")
    try:
        FleetKeys(top["fleet"])
    except SightlinkError as exc:
        raise fail("fleet", str(exc)) from None
    world = top["world"]
    if ("/" in world or world.endswith((".geojson", ".json", ".yaml"))) and base is not None:
        world = str((base / world).resolve()) if not os.path.isabs(world) else world

    master_given = [k for k in ("key_file", "key_hex") if k in sec]
    split_given = [k for k in ("fleet_key_file", "order_key_file") if k in sec]
    if len(master_given) > 1 or (master_given and split_given):
        raise fail("security", "set fleet_key_file and order_key_file, or (bench only) one of key_file "
                               "and key_hex")
    if split_given and len(split_given) != 2:
        raise fail("security", "fleet_key_file and order_key_file go together")
    if not master_given and not split_given:
        raise fail("security", "set fleet_key_file and order_key_file, or exactly one of key_file and key_hex")
    if master_given:
        master = (key_from("security.key_file", sec["key_file"]) if "key_file" in sec
                  else parse_key(sec["key_hex"], f"{source}: security.key_hex"))
        fleet, order = fleet_key(master), order_key(master, vehicle_id)
    else:
        fleet = key_from("security.fleet_key_file", sec["fleet_key_file"])
        order = key_from("security.order_key_file", sec["order_key_file"])

    tls_keys = [k for k in ("tls_ca_file", "tls_cert_file", "tls_key_file") if k in zn]
    if tls_keys and len(tls_keys) != 3:
        raise fail("zenoh", "tls_ca_file, tls_cert_file and tls_key_file go together")
    try:
        tls = None
        if tls_keys:
            tls = TlsSettings(str(path_of(zn["tls_ca_file"], "zenoh.tls_ca_file")),
                              str(path_of(zn["tls_cert_file"], "zenoh.tls_cert_file")),
                              str(path_of(zn["tls_key_file"], "zenoh.tls_key_file")))
        zenoh = ZenohSettings(listen=endpoints(_strings(zn.get("listen", []), "zenoh.listen", fail)),
                              connect=endpoints(_strings(zn.get("connect", []), "zenoh.connect", fail)),
                              mode=zn.get("mode", "peer"), tls=tls)
    except SightlinkError as exc:
        raise fail("zenoh", str(exc)) from None

    def num(table: dict, section: str, name: str, default, *, zero: bool = False, hi: float | None = None):
        value = table.get(name, default)
        key = f"{section}.{name}" if section else name
        if not math.isfinite(value) or value < 0 or (value == 0 and not zero):
            raise fail(key, f"must be {'>= 0' if zero else '> 0'}, got {value!r}")
        if hi is not None and value > hi:
            raise fail(key, f"at most {hi:g}, got {value!r}")
        return value

    A, O = AutopilotConfig, OrderConfig
    signing = None
    if "signing_key_file" in ap:
        signing = key_from("autopilot.signing_key_file", ap["signing_key_file"])
        if len(signing) != 32:
            raise fail("autopilot.signing_key_file", f"a MAVLink 2 signing key is 32 bytes, got {len(signing)}")
    autopilot = AutopilotConfig(
        address=ap.get("address", A.address),
        baud=num(ap, "autopilot", "baud", A.baud),
        link_timeout_s=num(ap, "autopilot", "link_timeout_s", A.link_timeout_s, hi=60),
        command_timeout_s=num(ap, "autopilot", "command_timeout_s", A.command_timeout_s, hi=30),
        command_retries=num(ap, "autopilot", "command_retries", A.command_retries, zero=True, hi=20),
        arm=ap.get("arm", A.arm),
        arm_retry_s=num(ap, "autopilot", "arm_retry_s", A.arm_retry_s, zero=True, hi=600),
        source_system=num(ap, "autopilot", "source_system", A.source_system, hi=255),
        signing_key=signing, fence=ap.get("fence", A.fence),
    )
    try:
        from rover.autopilot import parse_address
        parse_address(autopilot.address, autopilot.baud)
    except SightlinkError as exc:
        raise fail("autopilot.address", str(exc)) from None

    method = od.get("method", O.method)
    if method not in ("guided", "mission"):
        raise fail("orders.method", f"must be 'guided' or 'mission', got {method!r}")
    max_waypoints = num(od, "orders", "max_waypoints", O.max_waypoints)
    if max_waypoints > 765:
        raise fail("orders.max_waypoints", "at most 765 waypoints fit one order (255 parts of 3)")
    orders = OrderConfig(
        arrival_tolerance_m=num(od, "orders", "arrival_tolerance_m", O.arrival_tolerance_m, hi=100),
        max_waypoints=max_waypoints, method=method,
        progress_rate_hz=num(od, "orders", "progress_rate_hz", O.progress_rate_hz, hi=50),
        hold_on_arrival=od.get("hold_on_arrival", O.hold_on_arrival),
        start_timeout_s=num(od, "orders", "start_timeout_s", O.start_timeout_s, hi=3600),
        clearance_m=num(od, "orders", "clearance_m", O.clearance_m, zero=True, hi=50),
        speed_m_s=num(od, "orders", "speed_m_s", O.speed_m_s, hi=100),
        deadline_factor=num(od, "orders", "deadline_factor", O.deadline_factor, hi=100),
        deadline_margin_s=num(od, "orders", "deadline_margin_s", O.deadline_margin_s, zero=True, hi=3600),
        stall_timeout_s=num(od, "orders", "stall_timeout_s", O.stall_timeout_s, hi=3600),
        stall_progress_m=num(od, "orders", "stall_progress_m", O.stall_progress_m, hi=100),
        position_max_age_s=num(od, "orders", "position_max_age_s", O.position_max_age_s, hi=60),
        max_expiry_s=num(od, "orders", "max_expiry_s", O.max_expiry_s, hi=86400),
    )
    if orders.deadline_factor < 1:
        raise fail("orders.deadline_factor", f"must be >= 1 (a deadline shorter than the drive), "
                                             f"got {orders.deadline_factor!r}")
    # Starting an order is mode change + arming (with its retries) + first target. A start
    # that can outlast its timeout would be cut off while the autopilot is still taking it;
    # the daemon cancels such a start for good, but a configuration that plans for it is wrong.
    one_command = autopilot.command_timeout_s * (autopilot.command_retries + 1)
    start_needs = 3 * one_command + autopilot.link_timeout_s + (autopilot.arm_retry_s if autopilot.arm else 0)
    if start_needs >= orders.start_timeout_s:
        raise fail("orders.start_timeout_s",
                   f"must exceed what a start may take: autopilot.arm_retry_s + 3 commands "
                   f"({one_command:g} s each with retries) + autopilot.link_timeout_s = {start_needs:g} s, "
                   f"got {orders.start_timeout_s:g}")
    rate = num(top, "", "state_rate_hz", 2.0, hi=50)
    window = num(sec, "security", "window_s", 30.0, hi=3600)
    state_dir = top.get("state_directory")
    if state_dir is not None:
        state_dir = str(path_of(state_dir, "state_directory"))
    else:
        state_dir = os.environ.get("STATE_DIRECTORY", "").split(":")[0] or None  # systemd's StateDirectory=
    return RoverConfig(vehicle_id=vehicle_id, fleet=top["fleet"], world=world, fleet_key=fleet, order_key=order,
                       zenoh=zenoh, autopilot=autopilot, orders=orders, state_rate_hz=float(rate),
                       window_s=float(window), state_directory=state_dir,
                       master_key_on_board=bool(master_given), source=source)


def _check_schema(data: dict, fail) -> None:
    for key, value in data.items():
        if isinstance(value, dict):
            if key not in _SCHEMA or key == "":
                raise fail(f"[{key}]", f"unknown section (known: {', '.join(s for s in _SCHEMA if s)})")
            _check_table(value, _SCHEMA[key], f"{key}.", fail)
        else:
            _check_table({key: value}, _SCHEMA[""], "", fail)


def config_text(vehicle_id: int, fleet: str, world: str, autopilot: str, *, key_file: str | None = None,
                key_hex: str | None = None, listen: Sequence[str] = (), connect: Sequence[str] = (),
                state_rate_hz: float = 2.0, link_timeout_s: float | None = None,
                state_directory: str | None = None, security: dict | None = None,
                autopilot_options: dict | None = None, zenoh_options: dict | None = None,
                **orders: Any) -> str:
    """A rover.toml for scripts that start daemons (the demo, tests); `orders` go to [orders].

    `key_file`/`key_hex` give the master key (bench mode); `security` adds or replaces keys
    of [security]. The text is validated by parsing it back when it names no files.
    """
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)  # a JSON string is a valid TOML basic string
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    sec = {"key_file": key_file} if key_file is not None else ({"key_hex": key_hex} if key_hex else {})
    sec.update(security or {})
    ap = {"address": autopilot, **({"link_timeout_s": float(link_timeout_s)} if link_timeout_s is not None else {}),
          **(autopilot_options or {})}
    zn = {"listen": list(listen), "connect": list(connect), **(zenoh_options or {})}
    lines = [f"vehicle_id = {vehicle_id}", f"fleet = {value(fleet)}", f"world = {value(world)}",
             f"state_rate_hz = {value(float(state_rate_hz))}",
             *([f"state_directory = {value(state_directory)}"] if state_directory else []),
             "", "[security]", *(f"{k} = {value(v)}" for k, v in sec.items() if v is not None),
             "", "[autopilot]", *(f"{k} = {value(v)}" for k, v in ap.items()),
             "", "[zenoh]", *(f"{k} = {value(v)}" for k, v in zn.items())]
    if orders:
        lines += ["", "[orders]", *(f"{k} = {value(v)}" for k, v in orders.items())]
    text = "\n".join(lines) + "\n"
    if key_hex is not None and not security and not any(k.endswith("_file") for k in {**ap, **zn}):
        parse_config(tomllib.loads(text), source="config_text")
    return text
