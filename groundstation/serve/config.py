"""The ground-station service's configuration: `gs.toml` read, checked and written.

`load_config` reads the file through `planning.inputs.read_toml` and `parse_config` checks
every table against `_SCHEMA` and the bounds of `_LIMITS` (the daemons' shared checks in
`comms.daemonconfig`), the first problem one `SightlinkError` naming the key; `config_text`
writes a file for the scripts that start the service. Every key is described in
`systemd/gs.example.toml`. Linear in the size of the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from planning.errors import SightlinkError

DEFAULT_PATH = "/etc/sightlink/gs.toml"


@dataclass(frozen=True)
class Limits:
    """[limits]: when the service steps in and how far its orders go (bounds in `_LIMITS`)."""

    hold_off_s: float = 10.0         # units missing this long with no repair awarded: step in
    min_interval_s: float = 30.0     # at least this long between two placements
    state_max_age_s: float = 10.0    # older vehicle states (and beacons) are not used
    clearance_m: float = 0.5         # kept from obstacles by every path sent
    arrived_m: float = 0.5           # a vehicle this close to its point gets no order
    range_m: float | None = None     # line-of-sight range cap of the placement
    order_expiry_s: float = 60.0     # an order is void after this
    reply_timeout_s: float = 5.0     # wait for a vehicle to take an order
    max_waypoints: int = 64          # longest order sent (the rover's orders.max_waypoints)
    drive_speed_mps: float = 1.0     # to turn an awarded repair's cost into its drive time
    keep_decisions: int = 16         # decisions kept for status
    # when to place the fleet: "fallback" (the auction hands a unit over, or units stay missing
    # hold_off_s with no repair awarded), "central" (whenever the newest validity report says
    # invalid: the whole fleet re-placed from what the service hears), "off" (watch only)
    policy: str = "fallback"


@dataclass(frozen=True)
class ServeConfig:
    """A checked gs.toml: the fleet, this station's identity and roster, its transports and limits."""

    fleet: str
    station_id: int
    world: str
    key: Any = field(repr=False)      # comms.auth.Credentials: the station's own identity and the roster
    vehicles: tuple[int, ...]
    units: tuple[int, ...]
    zenoh: Any = None                # comms.zenoh_transport.ZenohSettings
    xbee: Any = None                 # comms.xbee_transport.XBeeConfig
    limits: Limits = Limits()
    window_s: float = 30.0
    source: str = "<memory>"
    skew_s: float = 2.0
    clock: Any = None                # comms.clock.FleetClock ([clock]); None: the wall's


POLICIES = ("fallback", "central", "off")

_SCHEMA: dict[str, dict[str, tuple[type, ...]]] = {
    "": {"fleet": (str,), "station_id": (int,), "world": (str,)},
    "security": {"identity_file": (str,), "roster_file": (str,), "authority_file": (str,), "key_file": (str,),
                 "window_s": (int, float), "skew_s": (int, float)},
    "zenoh": {"mode": (str,), "listen": (list,), "connect": (list,)},
    "roster": {"vehicles": (list,), "units": (list,)},
    "clock": {"speedup": (int, float), "origin_unix": (int, float)},
    "limits": {name: ((str,) if name == "policy" else (int,) if name in ("max_waypoints", "keep_decisions")
                      else (int, float)) for name in Limits.__dataclass_fields__},
}
#: [limits]: (zero allowed, upper bound) of each value; times in seconds, lengths in metres
_LIMITS: dict[str, tuple[bool, float]] = {
    "hold_off_s": (True, 3600.0), "min_interval_s": (True, 86400.0), "state_max_age_s": (False, 3600.0),
    "clearance_m": (True, 50.0), "arrived_m": (True, 100.0), "range_m": (False, 1e5),
    "order_expiry_s": (False, 86400.0), "reply_timeout_s": (False, 600.0),
    "max_waypoints": (False, 765), "drive_speed_mps": (False, 100.0), "keep_decisions": (False, 10_000),
}


def load_config(path: str | os.PathLike) -> ServeConfig:
    from planning.inputs import read_toml
    p = Path(path)
    data = read_toml(p, what="ground-station configuration", max_bytes=1 << 20, max_depth=8)
    return parse_config(data, str(p), p.parent)


def parse_config(data: dict, source: str = "<memory>", base: Path | None = None) -> ServeConfig:
    """Validate a parsed gs.toml; the first problem is one SightlinkError naming the key."""
    from comms.daemonconfig import (check_schema, config_path, fleet_name, interval, number, world_name, xbee_config,
                                     zenoh_settings)

    def fail(key: str, message: str) -> SightlinkError:
        return SightlinkError(f"{source}: {key}: {message}")

    check_schema(data, _SCHEMA, fail, own=("xbee",))
    for name in ("fleet", "world"):
        if name not in data:
            raise fail(name, "missing (required)")
    fleet_name(data["fleet"], fail)
    station = data.get("station_id", 0xFF00)
    if not 0xFF00 <= station <= 0xFFFE:
        raise fail("station_id", f"must be in {0xFF00}..{0xFFFE} (the ground stations' ids), got {station}")
    world = world_name(data["world"], base)

    sec = data.get("security", {})

    def path_of(value: str, key: str) -> Path:
        return config_path(value, key, base, fail)

    from comms.auth import Role, credentials_from_table
    key = credentials_from_table(sec, station, Role.GROUND_STATION, path_of, fail, str(data["fleet"]))
    window_s = float(sec.get("window_s", 30.0))
    if not 1 <= window_s <= 600:
        raise fail("security.window_s", f"must be in 1..600 s, got {window_s:g}")
    skew_s = float(sec.get("skew_s", 2.0))
    if not 0 < skew_s <= window_s:
        raise fail("security.skew_s", f"must be in 0..window_s ({window_s:g}) s and > 0, got {skew_s:g}")

    roster = data.get("roster", {})
    ids = {}
    for kind in ("vehicles", "units"):
        items = roster.get(kind, [])
        if not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < 0xFF00 for i in items):
            raise fail(f"roster.{kind}", "expected a list of ids in 0..65279")
        if len(set(items)) != len(items):
            raise fail(f"roster.{kind}", "ids must be unique")
        ids[kind] = tuple(sorted(items))
    if not ids["vehicles"]:
        raise fail("roster.vehicles", "at least one vehicle is needed")
    try:
        from comms.protocol import Roster
        Roster(ids["vehicles"], ids["units"])
    except ValueError as exc:
        raise fail("roster", str(exc)) from None

    zenoh = zenoh_settings(data["zenoh"], fail) if "zenoh" in data else None
    xbee = xbee_config(data["xbee"], source) if "xbee" in data else None
    if zenoh is None and xbee is None:
        raise fail("zenoh", "no transport: give a [zenoh] table, an [xbee] table, or both")

    lim = dict(data.get("limits", {}))
    if lim.get("policy", "fallback") not in POLICIES:
        raise fail("limits.policy", f"must be one of {', '.join(POLICIES)}, got {lim['policy']!r}")
    if lim.get("max_waypoints", 1) > 765:
        raise fail("limits.max_waypoints", "at most 765 waypoints fit one order (255 parts of 3)")
    for name, value in lim.items():
        if name == "policy":
            continue
        zero, hi = _LIMITS[name]
        check = interval if name.endswith("_s") else number
        check(value, f"limits.{name}", fail, zero=zero, hi=hi)
    limits = Limits(**{k: (float(v) if isinstance(Limits.__dataclass_fields__[k].default, float)
                           or k == "range_m" else v) for k, v in lim.items()})
    from comms.clock import clock_from_table
    return ServeConfig(str(data["fleet"]), station, world, key, ids["vehicles"], ids["units"], zenoh, xbee,
                       limits, window_s, source, skew_s, clock_from_table(data.get("clock"), fail))


def config_text(fleet: str, world: str, *, key_file: str | None = None, vehicles: list[int], units: list[int],
                station_id: int = 0xFF00, zenoh: dict | None = None, xbee: dict | None = None,
                limits: dict | None = None, security: dict | None = None, clock: dict | None = None) -> str:
    """A gs.toml for scripts that start the service (the mission, tests); `zenoh`, `xbee`,
    `limits`, `security` (the identity files, `comms.auth.security_table`; else the bench
    `key_file`) and `clock` (`comms.clock`) are whole tables."""
    from comms.daemonconfig import toml_text

    return toml_text({"fleet": fleet, "station_id": station_id, "world": world},
                     {"security": security or {"key_file": key_file}, "roster": {"vehicles": list(vehicles), "units": list(units)},
                      "zenoh": zenoh, "xbee": xbee, "limits": limits, "clock": clock})
