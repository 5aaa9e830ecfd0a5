"""The unit beacon daemon's configuration: one TOML file (`/etc/sightlink/unit.toml`), validated.

Every key is documented in `systemd/unit.example.toml`. Loading checks types and ranges,
rejects unknown keys and sections, reads the fleet key file, and reports the first problem
as one `SightlinkError` naming the file and the key. The table checks are those of every
daemon (`comms.service`), so the rover's and the unit's errors read alike.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from comms.auth import load_key, parse_key
from comms.clock import FleetClock, WallClock, clock_from_table
from comms.service import check_table as _check_table
from comms.service import positive as _positive
from comms.service import strings as _strings
from comms.transport import FleetKeys
from comms.xbee_transport import XBeeConfig
from comms.zenoh_transport import ZenohSettings, endpoints
from planning.errors import SightlinkError

DEFAULT_PATH = "/etc/sightlink/unit.toml"

#: highest beacon rate accepted; gpsd receivers rarely give more than 10 fixes a second
MAX_RATE_HZ = 10.0


@dataclass(frozen=True)
class GpsdConfig:
    host: str = "127.0.0.1"
    port: int = 2947
    #: a fix older than this (no new report from gpsd) is reported as no fix
    fix_timeout_s: float = 3.0
    #: a fix whose horizontal error estimate exceeds this is reported as no fix (0: any)
    max_accuracy_m: float = 0.0


@dataclass(frozen=True)
class UnitConfig:
    unit_id: int
    fleet: str
    world: str
    key: bytes = field(repr=False)
    zenoh: ZenohSettings | None
    xbee: XBeeConfig | None = None
    gpsd: GpsdConfig = GpsdConfig()
    beacon_rate_hz: float = 1.0
    source: str = "<memory>"
    #: the fleet's time base ([clock], `comms.clock`): beacons are stamped and paced by it
    clock: FleetClock = field(default_factory=WallClock, compare=False)


_SCHEMA: dict[str, dict[str, type | tuple[type, ...]]] = {
    "": {"unit_id": int, "fleet": str, "world": str, "beacon_rate_hz": (int, float)},
    "security": {"key_file": str, "key_hex": str},
    "gpsd": {"host": str, "port": int, "fix_timeout_s": (int, float), "max_accuracy_m": (int, float)},
    "zenoh": {"mode": str, "listen": list, "connect": list},
    "clock": {"speedup": (int, float), "origin_unix": (int, float)},
}
#: tables checked by their own loader (comms.xbee_transport.XBeeConfig.from_table)
_OWN_TABLES = ("xbee",)


def _check_schema(data: dict, fail) -> None:
    for key, value in data.items():
        if isinstance(value, dict):
            if key in _OWN_TABLES:
                continue
            if key not in _SCHEMA or key == "":
                known = [s for s in _SCHEMA if s] + list(_OWN_TABLES)
                raise fail(f"[{key}]", f"unknown section (known: {', '.join(known)})")
            _check_table(value, _SCHEMA[key], f"{key}.", fail)
        else:
            _check_table({key: value}, _SCHEMA[""], "", fail)


def load_config(path: str | os.PathLike = DEFAULT_PATH) -> UnitConfig:
    """Read and validate a unit configuration file."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise SightlinkError(f"cannot read unit configuration {p}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SightlinkError(f"{p}: not valid TOML: {exc}") from None
    return parse_config(data, source=str(p), base=p.parent)


def parse_config(data: dict[str, Any], source: str = "<memory>", base: Path | None = None) -> UnitConfig:
    """Validate an already parsed TOML document (paths are relative to `base`)."""
    def fail(key: str, message: str) -> SightlinkError:
        return SightlinkError(f"{source}: {key}: {message}")

    _check_schema(data, fail)
    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    sec, gp = data.get("security", {}), data.get("gpsd", {})
    for name in ("unit_id", "fleet", "world"):
        if name not in top:
            raise fail(name, "missing (required)")
    unit_id = top["unit_id"]
    if not 1 <= unit_id <= 0xFEFF:
        raise fail("unit_id", f"must be in 1..{0xFEFF} (ids from 0xFF00 are ground stations), got {unit_id}")
    try:
        FleetKeys(top["fleet"])
    except SightlinkError as exc:
        raise fail("fleet", str(exc)) from None
    world = top["world"]
    if ("/" in world or world.endswith((".geojson", ".json", ".yaml"))) and base is not None \
            and not os.path.isabs(world):
        world = str((base / world).resolve())

    if ("key_file" in sec) == ("key_hex" in sec):
        raise fail("security", "set exactly one of key_file and key_hex")
    if "key_file" in sec:
        expanded = os.path.expandvars(sec["key_file"])  # "$CREDENTIALS_DIRECTORY/fleet.key"
        if "$" in expanded:
            raise fail("security.key_file", f"{sec['key_file']!r} names an unset environment variable")
        key_path = Path(expanded)
        key = load_key(key_path if key_path.is_absolute() or base is None else base / key_path)
    else:
        key = parse_key(sec["key_hex"], f"{source}: security.key_hex")

    zenoh = None
    if "zenoh" in data:
        zn = data["zenoh"]
        try:
            zenoh = ZenohSettings(listen=endpoints(_strings(zn.get("listen", []), "zenoh.listen", fail)),
                                  connect=endpoints(_strings(zn.get("connect", []), "zenoh.connect", fail)),
                                  mode=zn.get("mode", "peer"))
        except SightlinkError as exc:
            raise fail("zenoh", str(exc)) from None
    xbee = XBeeConfig.from_table(data["xbee"], source) if "xbee" in data else None
    if zenoh is None and xbee is None:
        raise fail("[zenoh]", "missing: the beacon needs a transport ([zenoh], [xbee] or both)")

    port = gp.get("port", GpsdConfig.port)
    if not 1 <= port <= 65535:
        raise fail("gpsd.port", f"must be in 1..65535, got {port}")
    host = gp.get("host", GpsdConfig.host)
    if not host or any(c.isspace() for c in host):
        raise fail("gpsd.host", f"expected a host name or address, got {host!r}")
    gpsd = GpsdConfig(
        host=host, port=port,
        fix_timeout_s=float(_positive(gp.get("fix_timeout_s", GpsdConfig.fix_timeout_s), "gpsd.fix_timeout_s", fail)),
        max_accuracy_m=float(_positive(gp.get("max_accuracy_m", GpsdConfig.max_accuracy_m),
                                       "gpsd.max_accuracy_m", fail, zero=True)),
    )
    rate = _positive(top.get("beacon_rate_hz", UnitConfig.beacon_rate_hz), "beacon_rate_hz", fail)
    if rate > MAX_RATE_HZ:
        raise fail("beacon_rate_hz", f"at most {MAX_RATE_HZ:g} Hz, got {rate}")
    return UnitConfig(unit_id=unit_id, fleet=top["fleet"], world=world, key=key, zenoh=zenoh, xbee=xbee, gpsd=gpsd,
                      beacon_rate_hz=float(rate), source=source, clock=clock_from_table(data.get("clock"), fail))


def config_text(unit_id: int, fleet: str, world: str, *, key_file: str, gpsd_port: int,
                beacon_rate_hz: float = UnitConfig.beacon_rate_hz, fix_timeout_s: float = GpsdConfig.fix_timeout_s,
                zenoh: dict | None = None, xbee: dict | None = None, clock: dict | None = None) -> str:
    """A unit.toml for scripts that start unit daemons (the mission, tests): `zenoh` is the
    [zenoh] table ({listen, connect}), `xbee` the [xbee] one; at least one of them; `clock`
    the fleet's clock (`comms.clock`)."""
    from comms.service import toml_text

    return toml_text({"unit_id": unit_id, "fleet": fleet, "world": world, "beacon_rate_hz": float(beacon_rate_hz)},
                     {"security": {"key_file": key_file}, "gpsd": {"port": gpsd_port, "fix_timeout_s": float(fix_timeout_s)},
                      "zenoh": zenoh, "xbee": xbee, "clock": clock})
