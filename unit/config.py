"""The unit beacon daemon's configuration: one TOML file (`/etc/sightlink/unit.toml`), validated.

Every key is documented in `systemd/unit.example.toml`. Loading reads the file through
`planning.inputs` (a regular file, bounded size and nesting, UTF-8, finite numbers), checks
types and ranges, rejects unknown keys and sections, reads the unit's identity (`comms.auth`:
its own key, the signed roster, the authority's public key; or, bench only, the fleet master
key), and reports the first problem as one `SightlinkError` naming the file and the key. The
checks are those of every daemon (`comms.daemonconfig`), so the daemons' errors read alike.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from comms.auth import SECURITY_KEYS, Credentials, Role, credentials_from_table
from comms.clock import FleetClock, WallClock, clock_from_table
from comms.daemonconfig import (check_schema, config_path, fleet_name, interval, member_id, number, port, rate, toml_text,
                                 world_name, xbee_config, zenoh_settings)
from comms.xbee_transport import XBeeConfig
from comms.zenoh_transport import ZenohSettings
from planning.errors import SightlinkError
from planning.inputs import read_toml

DEFAULT_PATH = "/etc/sightlink/unit.toml"
#: largest configuration file read
MAX_CONFIG_BYTES = 1 << 20

#: highest beacon rate accepted; gpsd receivers rarely give more than 10 fixes a second
MAX_RATE_HZ = 10.0
#: longest gpsd silence before the fix counts as lost
MAX_FIX_TIMEOUT_S = 600.0
#: largest error estimate that may be set as the limit of a usable fix (10 km: any GNSS fix)
MAX_ACCURACY_M = 10_000.0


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
    key: Credentials = field(repr=False)
    zenoh: ZenohSettings | None
    xbee: XBeeConfig | None = None
    gpsd: GpsdConfig = GpsdConfig()
    beacon_rate_hz: float = 1.0
    source: str = "<memory>"
    #: the fleet's time base ([clock], `comms.clock`): beacons are stamped and paced by it
    clock: FleetClock = field(default_factory=WallClock, compare=False)


_SCHEMA: dict[str, dict[str, type | tuple[type, ...]]] = {
    "": {"unit_id": int, "fleet": str, "world": str, "beacon_rate_hz": (int, float)},
    "security": dict(SECURITY_KEYS),
    "gpsd": {"host": str, "port": int, "fix_timeout_s": (int, float), "max_accuracy_m": (int, float)},
    "zenoh": {"mode": str, "listen": list, "connect": list},
    "clock": {"speedup": (int, float), "origin_unix": (int, float)},
}
#: tables checked by their own loader (comms.xbee_transport.XBeeConfig.from_table)
_OWN_TABLES = ("xbee",)


def load_config(path: str | os.PathLike = DEFAULT_PATH) -> UnitConfig:
    """Read and validate a unit configuration file."""
    p = Path(path)
    data = read_toml(p, what="unit configuration", max_bytes=MAX_CONFIG_BYTES)
    return parse_config(data, source=str(p), base=p.parent)


def parse_config(data: dict[str, Any], source: str = "<memory>", base: Path | None = None) -> UnitConfig:
    """Validate an already parsed TOML document (paths are relative to `base`)."""
    def fail(key: str, message: str) -> SightlinkError:
        return SightlinkError(f"{source}: {key}: {message}")

    check_schema(data, _SCHEMA, fail, own=_OWN_TABLES)
    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    sec, gp = data.get("security", {}), data.get("gpsd", {})
    for name in ("unit_id", "fleet", "world"):
        if name not in top:
            raise fail(name, "missing (required)")
    unit_id = member_id(top["unit_id"], "unit_id", fail)
    fleet_name(top["fleet"], fail)
    world = world_name(top["world"], base)

    def path_of(value: str, key: str) -> Path:
        return config_path(value, key, base, fail)

    key = credentials_from_table(sec, unit_id, Role.UNIT, path_of, fail, top["fleet"])

    zenoh = zenoh_settings(data["zenoh"], fail) if "zenoh" in data else None
    xbee = xbee_config(data["xbee"], source) if "xbee" in data else None
    if zenoh is None and xbee is None:
        raise fail("[zenoh]", "missing: the beacon needs a transport ([zenoh], [xbee] or both)")

    gpsd_port = port(gp.get("port", GpsdConfig.port), "gpsd.port", fail)
    host = gp.get("host", GpsdConfig.host)
    if not host or any(c.isspace() for c in host):
        raise fail("gpsd.host", f"expected a host name or address, got {host!r}")
    gpsd = GpsdConfig(
        host=host, port=gpsd_port,
        fix_timeout_s=interval(gp.get("fix_timeout_s", GpsdConfig.fix_timeout_s), "gpsd.fix_timeout_s", fail,
                               hi=MAX_FIX_TIMEOUT_S),
        max_accuracy_m=float(number(gp.get("max_accuracy_m", GpsdConfig.max_accuracy_m), "gpsd.max_accuracy_m",
                                    fail, zero=True, hi=MAX_ACCURACY_M)),
    )
    beacon_rate = rate(top.get("beacon_rate_hz", UnitConfig.beacon_rate_hz), "beacon_rate_hz", fail, hi=MAX_RATE_HZ)
    return UnitConfig(unit_id=unit_id, fleet=top["fleet"], world=world, key=key, zenoh=zenoh, xbee=xbee, gpsd=gpsd,
                      beacon_rate_hz=beacon_rate, source=source, clock=clock_from_table(data.get("clock"), fail))


def config_text(unit_id: int, fleet: str, world: str, *, key_file: str | None = None, gpsd_port: int,
                beacon_rate_hz: float = UnitConfig.beacon_rate_hz, fix_timeout_s: float = GpsdConfig.fix_timeout_s,
                zenoh: dict | None = None, xbee: dict | None = None, security: dict | None = None,
                clock: dict | None = None) -> str:
    """A unit.toml for scripts that start unit daemons (the mission, tests): `zenoh` is the
    [zenoh] table ({listen, connect}), `xbee` the [xbee] one; at least one of them. `security`
    is the [security] table (the unit's identity files), else the bench `key_file`; `clock` the
    fleet's clock (`comms.clock`)."""
    return toml_text({"unit_id": unit_id, "fleet": fleet, "world": world, "beacon_rate_hz": float(beacon_rate_hz)},
                     {"security": security or {"key_file": key_file}, "gpsd": {"port": gpsd_port, "fix_timeout_s": float(fix_timeout_s)},
                      "zenoh": zenoh, "xbee": xbee, "clock": clock})
