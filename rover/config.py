"""The rover daemon's configuration: one TOML file (`/etc/sightlink/rover.toml`), validated.

Every key is documented in `systemd/rover.example.toml`. Loading reads the file through
`planning.inputs` (a regular file, bounded size and nesting, finite numbers), checks types
and ranges, rejects unknown keys (a typo must not silently fall back to a default), reads
the key files (refused when group or others may read them), rejects combinations that
would let a refusal race a start, and reports the first problem as one `SightlinkError`
naming the file and the key. The world itself is loaded by the daemon.

Keys (`comms.auth`): in production a rover holds its own identity (`identity_file`), the
fleet's signed roster (`roster_file`) and the authority's public key (`authority_file`), all
issued by `sightlink-gs fleet keys`; it signs as itself and can speak for no other member.
`key_file` / `key_hex` give the fleet master key instead, from which every member's key is
derived — for a bench or a simulation only, since a rover holding it could speak for anyone.
"""

from __future__ import annotations

import importlib.util
import math
import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from comms.auth import SECURITY_KEYS, Credentials, Role, credentials_from_table, load_key
from comms.clock import FleetClock, WallClock, clock_from_table
from comms.daemonconfig import (check_schema, config_path, directory, fleet_name, member_id, number, rate,
                                 world_name, xbee_config, zenoh_settings)
from comms.protocol import Roster
from rover.markers import DEFAULT_MARKER_SIZE_M
from comms.xbee_transport import XBeeConfig
from comms.zenoh_transport import TlsSettings, ZenohSettings
from planning.errors import SightlinkError
from planning.inputs import read_toml

from rover.cli import DEFAULT_PATH  # noqa: F401 - defined where --help needs it without this module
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
class CameraMount:
    """One camera of a rover's rig: its `source` (cv2.VideoCapture: a V4L2 device or a stream
    URL), its intrinsics (`file`, OpenCV's calibration YAML; None: the default camera) and its
    mount yaw from the vehicle's heading (degrees, ENU: counter-clockwise, 0 looks ahead)."""

    source: str
    file: str | None = None
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class SensingConfig:
    """How the rover knows what it sees (`rover.sensing`, `rover.detect`).

    `camera` (one source or a list), `camera_file` (one for all, or one per camera) and
    `camera_yaw_deg` (one per camera; default: spread evenly from 0) make the camera rig,
    `cameras`; `camera` and `camera_file` keep the first camera's.
    """

    range_m: float | None = None      # line-of-sight range; None: unlimited
    max_age_s: float = 3.0            # a peer's position older than this is not seen
    period_s: float = 0.5             # how often the seen sets are worked out
    camera: str | None = None         # cv2.VideoCapture source (a V4L2 device or a stream URL)
    camera_file: str | None = None    # intrinsics in OpenCV's calibration YAML
    marker_size_m: float = DEFAULT_MARKER_SIZE_M  # side of the units' ArUco markers
    camera_fps: float = 5.0           # frames analysed per second
    #: detections farther than this are not trusted; None: where a marker still spans
    #: `rover.markers.MARKER_MIN_PX` pixels in each camera (from its calibration)
    camera_range_m: float | None = None
    cameras: tuple[CameraMount, ...] = ()


@dataclass(frozen=True)
class ValidityConfig:
    """The distributed validity protocol (`comms.validity`)."""

    period_s: float = 2.0
    min_gap_s: float = 0.5
    budget_ms: int = 3000
    retry_ms: int = 250
    #: a "valid" from a round that lasted longer (seconds) is not published; None: any round's
    valid_within_s: float | None = None


@dataclass(frozen=True)
class RecoveryConfig:
    """Local recovery (`rover.recovery`): bids (a shortest or a car-like path), the auction."""

    enabled: bool = True
    #: "shortest": a bid is the exact shortest path's length (milliseconds, the same at any
    #: speed-up or load) and the winner drives its legs as waypoints; "car": a bid is a car-like
    #: RRT* path planned within `plan_time_s` (`vehicle`, `turning_radius_m`, `iterations`)
    path: str = "shortest"
    vehicle: str = "dubins"           # or "reeds_shepp" for a rover that may reverse
    turning_radius_m: float = 2.0
    plan_time_s: float = 1.0          # planning budget of one bid
    iterations: int = 1500            # RRT* iterations of one bid at most
    waypoint_spacing_m: float = 2.0   # the path is driven as waypoints this far apart
    bid_ms: int = 1500
    answer_ms: int = 1200
    hold_off_s: float = 5.0
    #: bids aim at where the units will be (their beacons' velocity × the drive's time), and
    #: the unit must stay in sight `dwell_s` after arrival (`planning.repair.Lookahead`); off when
    #: left out, on in the example configuration with `proactive`, which needs it (with both the
    #: campaign kept the network valid longest, README "Many missions")
    lookahead: bool = False
    dwell_s: float = 10.0
    #: the drive speed assumed until drives are measured (m per second of the fleet's clock;
    #: None: the autopilot's WP_SPEED)
    drive_speed_m_s: float | None = None
    #: move before a unit leaves sight when its predicted exit is within `proactive_lead_s`
    proactive: bool = False
    proactive_lead_s: float = 20.0
    #: a unit is repaired at most once per this interval (a unit that lies about its position
    #: cannot keep the fleet driving)
    min_interval_s: float = 4.0
    #: a beacon farther than this from where a camera sees its unit is flagged and not acted on
    beacon_tolerance_m: float = 5.0


@dataclass(frozen=True)
class RoverConfig:
    vehicle_id: int
    fleet: str
    world: str
    credentials: Credentials = field(repr=False)
    zenoh: ZenohSettings | None
    xbee: XBeeConfig | None = None
    #: the vehicles and units in service ([roster]); None: no validity protocol, no recovery
    roster: Roster | None = None
    sensing: SensingConfig = SensingConfig()
    validity: ValidityConfig = ValidityConfig()
    recovery: RecoveryConfig = RecoveryConfig()
    autopilot: AutopilotConfig = AutopilotConfig()
    orders: OrderConfig = OrderConfig()
    state_rate_hz: float = 2.0
    window_s: float = 30.0
    skew_s: float = 2.0
    state_directory: str | None = None
    master_key_on_board: bool = False
    source: str = "<memory>"
    #: the fleet's time base ([clock]; `comms.clock`): every period, window and age above is in its seconds
    clock: FleetClock = field(default_factory=WallClock, compare=False)


_NUM = (int, float)
_SCHEMA: dict[str, dict[str, type | tuple[type, ...]]] = {
    "": {"vehicle_id": int, "fleet": str, "world": str, "state_rate_hz": _NUM, "state_directory": str},
    "security": {**SECURITY_KEYS, "window_s": _NUM, "skew_s": _NUM},
    "autopilot": {"address": str, "baud": int, "link_timeout_s": _NUM, "command_timeout_s": _NUM,
                  "command_retries": int, "arm": bool, "arm_retry_s": _NUM, "source_system": int,
                  "signing_key_file": str, "fence": bool},
    "zenoh": {"mode": str, "listen": list, "connect": list, "tls_ca_file": str, "tls_cert_file": str,
              "tls_key_file": str},
    "orders": {"arrival_tolerance_m": _NUM, "max_waypoints": int, "method": str, "progress_rate_hz": _NUM,
               "hold_on_arrival": bool, "start_timeout_s": _NUM, "clearance_m": _NUM, "speed_m_s": _NUM,
               "deadline_factor": _NUM, "deadline_margin_s": _NUM, "stall_timeout_s": _NUM,
               "stall_progress_m": _NUM, "position_max_age_s": _NUM, "max_expiry_s": _NUM},
    "roster": {"vehicles": list, "units": list},
    "clock": {"speedup": _NUM, "origin_unix": _NUM},
    "sensing": {"range_m": _NUM, "max_age_s": _NUM, "period_s": _NUM, "camera": (str, list),
                "camera_file": (str, list), "camera_yaw_deg": (int, float, list),
                "marker_size_m": _NUM, "camera_fps": _NUM, "camera_range_m": _NUM},
    "validity": {"period_s": _NUM, "min_gap_s": _NUM, "budget_ms": int, "retry_ms": int, "valid_within_s": _NUM},
    "recovery": {"enabled": bool, "path": str, "vehicle": str, "turning_radius_m": _NUM, "plan_time_s": _NUM,
                 "iterations": int, "waypoint_spacing_m": _NUM, "bid_ms": int, "answer_ms": int,
                 "lookahead": bool, "dwell_s": _NUM, "drive_speed_m_s": _NUM, "proactive": bool, "proactive_lead_s": _NUM,
                 "min_interval_s": _NUM, "beacon_tolerance_m": _NUM,
                 "hold_off_s": _NUM},
}
#: tables checked by their own loader (comms.xbee_transport.XBeeConfig.from_table)
_OWN_TABLES = ("xbee",)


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
        return config_path(value, key, base, fail)

    def key_from(key: str, value: str) -> bytes:
        try:
            return load_key(path_of(value, key))
        except SightlinkError as exc:
            raise fail(key, str(exc)) from None

    check_schema(data, _SCHEMA, fail, own=_OWN_TABLES)
    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    sec, ap, zn, od = (data.get(s, {}) for s in ("security", "autopilot", "zenoh", "orders"))

    for name in ("vehicle_id", "fleet", "world"):
        if name not in top:
            raise fail(name, "missing (required)")
    vehicle_id = member_id(top["vehicle_id"], "vehicle_id", fail)
    fleet_name(top["fleet"], fail)
    world = world_name(top["world"], base)

    credentials = credentials_from_table(sec, vehicle_id, Role.ROVER, path_of, fail, top["fleet"])
    master_given = credentials.bench

    tls_keys = [k for k in ("tls_ca_file", "tls_cert_file", "tls_key_file") if k in zn]
    if tls_keys and len(tls_keys) != 3:
        raise fail("zenoh", "tls_ca_file, tls_cert_file and tls_key_file go together")
    zenoh = None
    if "zenoh" in data or "xbee" not in data:  # without [zenoh] and [xbee]: Zenoh's defaults
        tls = None
        if tls_keys:
            try:
                tls = TlsSettings(str(path_of(zn["tls_ca_file"], "zenoh.tls_ca_file")),
                                  str(path_of(zn["tls_cert_file"], "zenoh.tls_cert_file")),
                                  str(path_of(zn["tls_key_file"], "zenoh.tls_key_file")))
            except SightlinkError as exc:
                raise fail("zenoh", str(exc)) from None
        zenoh = zenoh_settings(zn, fail, tls=tls)
    xbee = xbee_config(data["xbee"], source) if "xbee" in data else None  # None: Zenoh only

    def num(table: dict, section: str, name: str, default, *, zero: bool = False, hi: float | None = None):
        return number(table.get(name, default), f"{section}.{name}" if section else name, fail, zero=zero, hi=hi)

    def hz(table: dict, section: str, name: str, default, *, hi: float) -> float:
        return rate(table.get(name, default), f"{section}.{name}" if section else name, fail, hi=hi)

    A, O = AutopilotConfig, OrderConfig
    signing = None
    if "signing_key_file" in ap:
        signing = key_from("autopilot.signing_key_file", ap["signing_key_file"])
        if len(signing) != 32:
            raise fail("autopilot.signing_key_file", f"a MAVLink 2 signing key is 32 bytes, got {len(signing)}")
    autopilot = AutopilotConfig(
        address=ap.get("address", A.address),
        baud=num(ap, "autopilot", "baud", A.baud, hi=4_000_000),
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
        progress_rate_hz=hz(od, "orders", "progress_rate_hz", O.progress_rate_hz, hi=50),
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
    state_rate = hz(top, "", "state_rate_hz", 2.0, hi=50)
    window = num(sec, "security", "window_s", 30.0, hi=3600)
    skew = num(sec, "security", "skew_s", 2.0, hi=window)
    state_dir = top.get("state_directory")
    if state_dir is not None:
        state_dir = str(path_of(state_dir, "state_directory"))
    else:
        state_dir = os.environ.get("STATE_DIRECTORY", "").split(":")[0] or None  # systemd's StateDirectory=
    if state_dir is not None:
        state_dir = directory(state_dir, "state_directory", fail)
    roster = _roster(data.get("roster"), vehicle_id, fail)
    sensing, validity, recovery = _live_tables(data, num, hz, path_of, fail)
    return RoverConfig(vehicle_id=vehicle_id, fleet=top["fleet"], world=world, credentials=credentials,
                       zenoh=zenoh, xbee=xbee, roster=roster, sensing=sensing, validity=validity, recovery=recovery,
                       autopilot=autopilot, orders=orders, state_rate_hz=state_rate,
                       window_s=float(window), skew_s=float(skew), state_directory=state_dir,
                       master_key_on_board=bool(master_given), source=source,
                       clock=clock_from_table(data.get("clock"), fail))


def _roster(table: dict | None, me: int, fail) -> Roster | None:
    if table is None:
        return None
    ids = {}
    for name in ("vehicles", "units"):
        values = table.get(name, [])
        if not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 0xFEFF for v in values):
            raise fail(f"roster.{name}", f"expected a list of ids in 1..{0xFEFF}, got {values!r}")
        if len(set(values)) != len(values):
            raise fail(f"roster.{name}", "ids must be unique")
        ids[name] = values
    if me not in ids["vehicles"]:
        raise fail("roster.vehicles", f"must hold this rover's own vehicle_id {me}")
    if set(ids["vehicles"]) & set(ids["units"]):
        raise fail("roster.units", "an id cannot be a vehicle and a unit")
    if len(ids["vehicles"]) + len(ids["units"]) > 8 * 20:
        raise fail("roster", "at most 160 members fit the protocol's bitmaps")  # 20 bytes on the radio
    return Roster(tuple(ids["vehicles"]), tuple(ids["units"]))


def _have(module: str) -> bool:
    """Whether `module` can be imported, without importing it."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ValueError, ImportError):  # hidden (None in sys.modules) or a broken parent
        return False


def _live_tables(data: dict, num, hz, path_of, fail) -> tuple[SensingConfig, ValidityConfig, RecoveryConfig]:
    sn, va, rc = (data.get(s, {}) for s in ("sensing", "validity", "recovery"))
    S, V, R = SensingConfig, ValidityConfig, RecoveryConfig
    range_m = num(sn, "sensing", "range_m", 1.0, hi=1e5) if "range_m" in sn else None
    if "camera" in sn and not _have("cv2"):
        raise fail("sensing.camera", "detection needs OpenCV, which this installation lacks: "
                                     "pip install 'sightlink[camera]'")
    rig = _camera_rig(sn, path_of, fail)
    sensing = SensingConfig(
        range_m=None if range_m is None else float(range_m),
        max_age_s=float(num(sn, "sensing", "max_age_s", S.max_age_s, hi=600)),
        period_s=float(num(sn, "sensing", "period_s", S.period_s, hi=60)),
        camera=rig[0].source if rig else None,
        camera_file=rig[0].file if rig else None,
        cameras=rig,
        marker_size_m=float(num(sn, "sensing", "marker_size_m", S.marker_size_m, hi=10)),
        camera_fps=hz(sn, "sensing", "camera_fps", S.camera_fps, hi=60),
        camera_range_m=(float(num(sn, "sensing", "camera_range_m", 1.0, hi=1000)) if "camera_range_m" in sn
                        else None),
    )
    validity = ValidityConfig(
        period_s=float(num(va, "validity", "period_s", V.period_s, hi=600)),
        min_gap_s=float(num(va, "validity", "min_gap_s", V.min_gap_s, zero=True, hi=60)),
        budget_ms=num(va, "validity", "budget_ms", V.budget_ms, hi=0xFFFF),
        retry_ms=num(va, "validity", "retry_ms", V.retry_ms, hi=0xFFFF),
        valid_within_s=float(num(va, "validity", "valid_within_s", 1.0, hi=600)) if "valid_within_s" in va else None,
    )
    vehicle = rc.get("vehicle", R.vehicle)
    if vehicle not in ("dubins", "reeds_shepp"):
        raise fail("recovery.vehicle", f"must be 'dubins' or 'reeds_shepp', got {vehicle!r}")
    path = rc.get("path", R.path)
    if path not in ("shortest", "car"):
        raise fail("recovery.path", f"must be 'shortest' or 'car', got {path!r}")
    recovery = RecoveryConfig(
        enabled=rc.get("enabled", R.enabled), path=path, vehicle=vehicle,
        turning_radius_m=float(num(rc, "recovery", "turning_radius_m", R.turning_radius_m, hi=100)),
        plan_time_s=float(num(rc, "recovery", "plan_time_s", R.plan_time_s, hi=60)),
        iterations=num(rc, "recovery", "iterations", R.iterations, hi=100_000),
        waypoint_spacing_m=float(num(rc, "recovery", "waypoint_spacing_m", R.waypoint_spacing_m, hi=100)),
        bid_ms=num(rc, "recovery", "bid_ms", R.bid_ms, hi=0xFFFF),
        answer_ms=num(rc, "recovery", "answer_ms", R.answer_ms, hi=0xFFFF),
        hold_off_s=float(num(rc, "recovery", "hold_off_s", R.hold_off_s, zero=True, hi=3600)),
        lookahead=rc.get("lookahead", R.lookahead),
        dwell_s=float(num(rc, "recovery", "dwell_s", R.dwell_s, zero=True, hi=600)),
        drive_speed_m_s=float(num(rc, "recovery", "drive_speed_m_s", 1.0, hi=1000)) if "drive_speed_m_s" in rc else None,
        proactive=rc.get("proactive", R.proactive),
        proactive_lead_s=float(num(rc, "recovery", "proactive_lead_s", R.proactive_lead_s, hi=600)),
        min_interval_s=float(num(rc, "recovery", "min_interval_s", R.min_interval_s, zero=True, hi=3600)),
        beacon_tolerance_m=float(num(rc, "recovery", "beacon_tolerance_m", R.beacon_tolerance_m, hi=1000)),
    )
    if recovery.plan_time_s * 1000 >= recovery.bid_ms:
        raise fail("recovery.plan_time_s", f"a bid must be planned within the bidding window "
                                           f"(recovery.bid_ms = {recovery.bid_ms}), got {recovery.plan_time_s:g} s")
    return sensing, validity, recovery


def _camera_rig(sn: dict, path_of, fail) -> tuple[CameraMount, ...]:
    """The cameras of [sensing] `camera`, `camera_file`, `camera_yaw_deg` (see `SensingConfig`)."""
    def listed(key: str, kind) -> list | None:
        if key not in sn:
            return None
        value = sn[key]
        items = value if isinstance(value, list) else [value]
        if not items or not all(isinstance(v, kind) and not isinstance(v, bool) for v in items):
            raise fail(f"sensing.{key}", f"must be one value or a non-empty list of them, got {value!r}")
        return items

    sources = listed("camera", str)
    if sources is None:
        for key in ("camera_file", "camera_yaw_deg"):
            if key in sn:
                raise fail(f"sensing.{key}", "names no camera: set sensing.camera too")
        return ()
    if len(sources) > 8:
        raise fail("sensing.camera", f"at most 8 cameras, got {len(sources)}")
    n = len(sources)
    files = listed("camera_file", str) or [None]
    yaws = listed("camera_yaw_deg", (int, float)) or [360.0 * k / n for k in range(n)]
    if len(files) not in (1, n):
        raise fail("sensing.camera_file", f"one file for all cameras or one per camera ({n}), got {len(files)}")
    if len(yaws) != n:
        raise fail("sensing.camera_yaw_deg", f"one yaw per camera ({n}), got {len(yaws)}")
    if not all(math.isfinite(y) and -360 <= y <= 360 for y in yaws):
        raise fail("sensing.camera_yaw_deg", f"yaws must be finite degrees in [-360, 360], got {yaws}")
    files = files * n if len(files) == 1 else files
    return tuple(CameraMount(src, None if f is None else str(path_of(f, "sensing.camera_file")), float(y))
                 for src, f, y in zip(sources, files, yaws))


def config_text(vehicle_id: int, fleet: str, world: str, autopilot: str, *, key_file: str | None = None,
                key_hex: str | None = None, listen: Sequence[str] = (), connect: Sequence[str] = (),
                state_rate_hz: float = 2.0, link_timeout_s: float | None = None,
                state_directory: str | None = None, security: dict | None = None,
                autopilot_options: dict | None = None, zenoh_options: dict | None = None,
                tables: dict[str, dict] | None = None, zenoh: bool = True, **orders: Any) -> str:
    """A rover.toml for scripts that start daemons (the demo, tests); `orders` go to [orders].

    `key_file`/`key_hex` give the master key (bench mode); `security` adds or replaces keys
    of [security]; `tables` adds whole tables ({"roster": {...}, "xbee": {...}, ...});
    `zenoh=False` leaves [zenoh] out (a radio-only rover, with an [xbee] table). The text is
    validated by parsing it back when it names no files.
    """
    from comms.daemonconfig import toml_value as value

    sec = {"key_file": key_file} if key_file is not None else ({"key_hex": key_hex} if key_hex else {})
    sec.update(security or {})
    ap = {"address": autopilot, **({"link_timeout_s": float(link_timeout_s)} if link_timeout_s is not None else {}),
          **(autopilot_options or {})}
    zn = {"listen": list(listen), "connect": list(connect), **(zenoh_options or {})}
    lines = [f"vehicle_id = {vehicle_id}", f"fleet = {value(fleet)}", f"world = {value(world)}",
             f"state_rate_hz = {value(float(state_rate_hz))}",
             *([f"state_directory = {value(state_directory)}"] if state_directory else []),
             "", "[security]", *(f"{k} = {value(v)}" for k, v in sec.items() if v is not None),
             "", "[autopilot]", *(f"{k} = {value(v)}" for k, v in ap.items())]
    if zenoh:
        lines += ["", "[zenoh]", *(f"{k} = {value(v)}" for k, v in zn.items())]
    if orders:
        lines += ["", "[orders]", *(f"{k} = {value(v)}" for k, v in orders.items())]
    for name, table in (tables or {}).items():
        lines += ["", f"[{name}]", *(f"{k} = {value(v)}" for k, v in table.items() if v is not None)]
    text = "\n".join(lines) + "\n"
    if key_hex is not None and not security and not any(k.endswith("_file") for k in {**ap, **zn}) \
            and not any(k.endswith("_file") for t in (tables or {}).values() for k in t):
        parse_config(tomllib.loads(text), source="config_text")
    return text
