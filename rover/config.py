"""The rover daemon's configuration: one TOML file (`/etc/sightlink/rover.toml`), validated.

Every key is documented in `systemd/rover.example.toml`. Loading checks types and ranges,
rejects unknown keys (a typo must not silently fall back to a default), reads the fleet key
file, and reports the first problem as one `SightlinkError` naming the file and the key.
The world itself is loaded by the daemon (`planning.world.load_world`), not here.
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

from comms.auth import load_key, parse_key
from comms.transport import FleetKeys
from comms.zenoh_transport import ZenohSettings, endpoints
from planning.errors import SightlinkError

DEFAULT_PATH = "/etc/sightlink/rover.toml"


@dataclass(frozen=True)
class AutopilotConfig:
    address: str = "/dev/serial0"
    baud: int = 57600
    link_timeout_s: float = 3.0
    command_timeout_s: float = 1.0
    arm: bool = True
    arm_retry_s: float = 10.0


@dataclass(frozen=True)
class OrderConfig:
    arrival_tolerance_m: float = 1.5
    max_waypoints: int = 64
    method: str = "guided"
    progress_rate_hz: float = 1.0
    hold_on_arrival: bool = True
    start_timeout_s: float = 10.0


@dataclass(frozen=True)
class RoverConfig:
    vehicle_id: int
    fleet: str
    world: str
    key: bytes = field(repr=False)
    zenoh: ZenohSettings
    autopilot: AutopilotConfig = AutopilotConfig()
    orders: OrderConfig = OrderConfig()
    state_rate_hz: float = 2.0
    window_s: float = 30.0
    source: str = "<memory>"


_SCHEMA: dict[str, dict[str, type | tuple[type, ...]]] = {
    "": {"vehicle_id": int, "fleet": str, "world": str, "state_rate_hz": (int, float)},
    "security": {"key_file": str, "key_hex": str, "window_s": (int, float)},
    "autopilot": {"address": str, "baud": int, "link_timeout_s": (int, float),
                  "command_timeout_s": (int, float), "arm": bool, "arm_retry_s": (int, float)},
    "zenoh": {"mode": str, "listen": list, "connect": list},
    "orders": {"arrival_tolerance_m": (int, float), "max_waypoints": int, "method": str,
               "progress_rate_hz": (int, float), "hold_on_arrival": bool,
               "start_timeout_s": (int, float)},
}


def load_config(path: str | os.PathLike = DEFAULT_PATH) -> RoverConfig:
    """Read and validate a rover configuration file."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise SightlinkError(f"cannot read rover configuration {p}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SightlinkError(f"{p}: not valid TOML: {exc}") from None
    return parse_config(data, source=str(p), base=p.parent)


def parse_config(data: dict[str, Any], source: str = "<memory>", base: Path | None = None) -> RoverConfig:
    """Validate an already parsed TOML document (paths are relative to `base`)."""
    def fail(key: str, message: str) -> SightlinkError:
        return SightlinkError(f"{source}: {key}: {message}")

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

    if ("key_file" in sec) == ("key_hex" in sec):
        raise fail("security", "set exactly one of key_file and key_hex")
    if "key_file" in sec:
        # "$CREDENTIALS_DIRECTORY/fleet.key" under systemd's LoadCredential
        expanded = os.path.expandvars(sec["key_file"])
        if "$" in expanded:
            raise fail("security.key_file", f"{sec['key_file']!r} names an unset environment variable")
        key_path = Path(expanded)
        key = load_key(key_path if key_path.is_absolute() or base is None else base / key_path)
    else:
        key = parse_key(sec["key_hex"], f"{source}: security.key_hex")

    try:
        zenoh = ZenohSettings(listen=endpoints(_strings(zn.get("listen", []), "zenoh.listen", fail)),
                              connect=endpoints(_strings(zn.get("connect", []), "zenoh.connect", fail)),
                              mode=zn.get("mode", "peer"))
    except SightlinkError as exc:
        raise fail("zenoh", str(exc)) from None

    autopilot = AutopilotConfig(
        address=ap.get("address", AutopilotConfig.address),
        baud=_positive(ap.get("baud", AutopilotConfig.baud), "autopilot.baud", fail),
        link_timeout_s=_positive(ap.get("link_timeout_s", AutopilotConfig.link_timeout_s), "autopilot.link_timeout_s", fail),
        command_timeout_s=_positive(ap.get("command_timeout_s", AutopilotConfig.command_timeout_s),
                                    "autopilot.command_timeout_s", fail),
        arm=ap.get("arm", AutopilotConfig.arm),
        arm_retry_s=_positive(ap.get("arm_retry_s", AutopilotConfig.arm_retry_s), "autopilot.arm_retry_s", fail, zero=True),
    )
    try:
        from rover.autopilot import parse_address
        parse_address(autopilot.address, autopilot.baud)
    except SightlinkError as exc:
        raise fail("autopilot.address", str(exc)) from None

    method = od.get("method", OrderConfig.method)
    if method not in ("guided", "mission"):
        raise fail("orders.method", f"must be 'guided' or 'mission', got {method!r}")
    max_waypoints = _positive(od.get("max_waypoints", OrderConfig.max_waypoints), "orders.max_waypoints", fail)
    if max_waypoints > 765:
        raise fail("orders.max_waypoints", "at most 765 waypoints fit one order (255 parts of 3)")
    orders = OrderConfig(
        arrival_tolerance_m=_positive(od.get("arrival_tolerance_m", OrderConfig.arrival_tolerance_m),
                                      "orders.arrival_tolerance_m", fail),
        max_waypoints=max_waypoints, method=method,
        progress_rate_hz=_positive(od.get("progress_rate_hz", OrderConfig.progress_rate_hz), "orders.progress_rate_hz", fail),
        hold_on_arrival=od.get("hold_on_arrival", OrderConfig.hold_on_arrival),
        start_timeout_s=_positive(od.get("start_timeout_s", OrderConfig.start_timeout_s), "orders.start_timeout_s", fail),
    )
    rate = _positive(top.get("state_rate_hz", 2.0), "state_rate_hz", fail)
    if rate > 50:
        raise fail("state_rate_hz", f"at most 50 Hz, got {rate}")
    window = _positive(sec.get("window_s", 30.0), "security.window_s", fail)
    return RoverConfig(vehicle_id=vehicle_id, fleet=top["fleet"], world=world, key=key, zenoh=zenoh,
                       autopilot=autopilot, orders=orders, state_rate_hz=float(rate),
                       window_s=float(window), source=source)


def _check_schema(data: dict, fail) -> None:
    for key, value in data.items():
        if isinstance(value, dict):
            if key not in _SCHEMA or key == "":
                raise fail(f"[{key}]", f"unknown section (known: {', '.join(s for s in _SCHEMA if s)})")
            _check_table(value, _SCHEMA[key], f"{key}.", fail)
        else:
            _check_table({key: value}, _SCHEMA[""], "", fail)


def _check_table(table: dict, schema: dict, prefix: str, fail) -> None:
    for key, value in table.items():
        if key not in schema:
            raise fail(prefix + key, f"unknown key (known: {', '.join(schema)})")
        expected = schema[key]
        ok = isinstance(value, expected) and not (isinstance(value, bool) and bool not in
                                                  (expected if isinstance(expected, tuple) else (expected,)))
        if not ok:
            names = " or ".join(t.__name__ for t in (expected if isinstance(expected, tuple) else (expected,)))
            raise fail(prefix + key, f"expected {names.replace('str', 'a string').replace('list', 'a list')}, "
                                     f"got {value!r}")


def _strings(value: list, key: str, fail) -> list[str]:
    if not all(isinstance(v, str) for v in value):
        raise fail(key, "expected a list of strings")
    return value


def _positive(value, key: str, fail, zero: bool = False):
    if not math.isfinite(value) or value < 0 or (value == 0 and not zero):
        raise fail(key, f"must be {'>= 0' if zero else '> 0'}, got {value!r}")
    return value


def config_text(vehicle_id: int, fleet: str, world: str, autopilot: str, *, key_file: str | None = None,
                key_hex: str | None = None, listen: Sequence[str] = (), connect: Sequence[str] = (),
                state_rate_hz: float = 2.0, link_timeout_s: float | None = None, **orders: Any) -> str:
    """A rover.toml for scripts that start daemons (the demo, tests); `orders` go to [orders].

    The text is validated by parsing it back before it is returned.
    """
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)  # a JSON string is a valid TOML basic string
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    security = {"key_file": key_file} if key_file is not None else {"key_hex": key_hex}
    lines = [f"vehicle_id = {vehicle_id}", f"fleet = {value(fleet)}", f"world = {value(world)}",
             f"state_rate_hz = {value(float(state_rate_hz))}", "", "[security]",
             *(f"{k} = {value(v)}" for k, v in security.items() if v is not None), "", "[autopilot]",
             f"address = {value(autopilot)}",
             *([f"link_timeout_s = {value(float(link_timeout_s))}"] if link_timeout_s is not None else []),
             "", "[zenoh]", f"listen = {value(list(listen))}",
             f"connect = {value(list(connect))}"]
    if orders:
        lines += ["", "[orders]", *(f"{k} = {value(v)}" for k, v in orders.items())]
    text = "\n".join(lines) + "\n"
    if key_file is None:
        parse_config(tomllib.loads(text), source="config_text")
    return text
