"""`sightlink-rover --check`: read the autopilot's parameters and say what is missing.

The daemon relies on the autopilot for its last line of defence: the GCS failsafe (the
vehicle holds when the daemon's heartbeats stop) and the geofence (the vehicle holds before
it leaves free space). Both are parameters the daemon does not change on its own; this check
reads them over the parameter protocol and prints one line per requirement, `ok` or what to
set. ArduPilot 4.7 renamed SYSID_MYGCS to MAV_GCS_SYSID; either is accepted.
"""

from __future__ import annotations

from planning.errors import SightlinkError
from planning.loaders import load_world
from planning.world import World
from rover.autopilot import Autopilot, AutopilotError
from rover.config import RoverConfig


def world_of(config: RoverConfig) -> World:
    """The rover's world; it must have an origin, since the autopilot speaks latitude and longitude."""
    world = load_world(config.world)
    if world.origin is None:
        raise SightlinkError(f"world {world.name!r} has no origin (lat, lon); the autopilot needs one")
    return world


def open_autopilot(config: RoverConfig, world: World) -> Autopilot:
    """The autopilot link `config` describes (not yet open), in `world`'s frame; the daemon,
    `--check` and `doctor` all open it so."""
    ap = config.autopilot
    # one heartbeat a second of the fleet's clock: a sped-up autopilot's GCS failsafe counts
    # simulated seconds (ArduPilot SITL), so a wall-second heartbeat would trip it
    return Autopilot(ap.address, baud=ap.baud, origin=world.origin, link_timeout=ap.link_timeout_s,
                     command_timeout=ap.command_timeout_s, command_retries=ap.command_retries,
                     source_system=ap.source_system, signing_key=ap.signing_key,
                     heartbeat_interval=min(1.0, 1.0 / config.clock.rate))


def requirements(config: RoverConfig, values: dict[str, float | None]) -> list[tuple[bool, str]]:
    """(ok, line) per requirement, from the parameter values read (None: not on the autopilot)."""
    me = config.autopilot.source_system
    out: list[tuple[bool, str]] = []

    def have(name: str) -> float | None:
        return values.get(name)

    gcs = have("MAV_GCS_SYSID") if have("MAV_GCS_SYSID") is not None else have("SYSID_MYGCS")
    gcs_name = "MAV_GCS_SYSID" if have("MAV_GCS_SYSID") is not None else "SYSID_MYGCS"
    if gcs is None:
        out.append((False, "MAV_GCS_SYSID / SYSID_MYGCS: not on the autopilot; the GCS failsafe cannot "
                           "follow the daemon"))
    else:
        out.append((int(gcs) == me, f"{gcs_name} = {gcs:g}: " +
                    ("ok, the daemon is the autopilot's ground station" if int(gcs) == me
                     else f"set it to {me} (autopilot.source_system) so the failsafe follows the daemon")))
    fs = have("FS_GCS_ENABLE")
    out.append((bool(fs), "FS_GCS_ENABLE = " + ("missing" if fs is None else f"{fs:g}") + ": " +
                ("ok" if fs else "set it to 1 so the vehicle holds when the daemon's heartbeats stop")))
    action = have("FS_ACTION")
    out.append((action is not None and action != 0, "FS_ACTION = " + ("missing" if action is None else f"{action:g}")
                + ": " + ("ok" if action else "set it to 2 (Hold)")))
    timeout = have("FS_GCS_TIMEOUT")
    if timeout is not None:
        out.append((True, f"FS_GCS_TIMEOUT = {timeout:g} s: the vehicle holds this long after the daemon stops"))
    if config.autopilot.fence:
        enable, kind, fence_action = have("FENCE_ENABLE"), have("FENCE_TYPE"), have("FENCE_ACTION")
        out.append((bool(enable), "FENCE_ENABLE = " + ("missing" if enable is None else f"{enable:g}") + ": " +
                    ("ok" if enable else "set it to 1 so the uploaded world fence is enforced")))
        polygon = kind is not None and int(kind) & 4
        out.append((bool(polygon), "FENCE_TYPE = " + ("missing" if kind is None else f"{kind:g}") + ": " +
                    ("ok, polygons on" if polygon else "add 4 (inclusion/exclusion polygons)")))
        out.append((fence_action is not None and fence_action != 0,
                    "FENCE_ACTION = " + ("missing" if fence_action is None else f"{fence_action:g}") + ": " +
                    ("ok" if fence_action else "set it to 2 (Hold)")))
    radius, speed = have("WP_RADIUS"), have("WP_SPEED")
    out.append((radius is not None and radius > 0, "WP_RADIUS = " + ("missing" if radius is None else f"{radius:g} m")
                + (": orders arrive within it" if radius else
                   f": orders.arrival_tolerance_m = {config.orders.arrival_tolerance_m:g} m is used instead")))
    out.append((True, "WP_SPEED = " + ("missing" if speed is None else f"{speed:g} m/s") +
                (": order deadlines use it" if speed else f": orders.speed_m_s = {config.orders.speed_m_s:g} is used")))
    return out


NAMES = ["MAV_GCS_SYSID", "SYSID_MYGCS", "FS_GCS_ENABLE", "FS_ACTION", "FS_GCS_TIMEOUT", "FENCE_ENABLE",
         "FENCE_TYPE", "FENCE_ACTION", "WP_RADIUS", "WP_SPEED"]


def check_autopilot(config: RoverConfig, world: World, timeout: float = 10.0) -> int:
    """Print the requirements; 0 when all hold, 1 when something is missing or unreachable."""
    ap = open_autopilot(config, world)
    ap.link.heartbeats_paused = True  # a check must not become the autopilot's ground station
    with ap:
        try:
            ap.wait_connected(timeout)
            values = ap.params.get_many(NAMES, timeout=0.5, retries=2)
        except AutopilotError as exc:
            print(f"autopilot at {config.autopilot.address}: not reachable ({exc}); parameters not checked")
            return 1
    lines = requirements(config, values)
    for ok, line in lines:
        print(("  ok  " if ok else "  !!  ") + line)
    missing = sum(not ok for ok, _ in lines)
    print("autopilot: all set" if not missing else f"autopilot: {missing} setting(s) missing")
    return 0 if not missing else 1
