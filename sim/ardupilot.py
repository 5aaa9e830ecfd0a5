"""What the rover simulator copies from ArduPilot Rover (4.8-dev): parameters, streams, fences.

Values are ArduPilot's own, read from its source: parameter defaults from Rover/Parameters.cpp,
libraries/AR_WPNav, libraries/AC_Fence, libraries/AC_Avoidance and libraries/GCS_MAVLink
(`MAV_GCS_SYSID`: this version has no `SYSID_MYGCS` any more), overridden where SITL's
Tools/autotest/default_params/rover.parm sets them (WP_RADIUS 3, WP_SPEED 5, CRUISE_SPEED 5);
stream groups and their 1 Hz defaults from GCS_MAVLink_Parameters.cpp; the polygon fence
test of AC_PolyFence_loader. A fence check is O(total vertices) per step.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mav

REAL, INT8, INT16, INT32 = (mav.MAV_PARAM_TYPE_REAL32, mav.MAV_PARAM_TYPE_INT8,
                            mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_INT32)

#: name -> (default, MAVLink type); the order is the parameter index
PARAMETERS: dict[str, tuple[float, int]] = {
    "MAV_SYSID": (1, INT16),
    "MAV_GCS_SYSID": (255, INT16),
    "MAV_GCS_SYSID_HI": (0, INT16),
    "INITIAL_MODE": (0, INT8),
    "CRUISE_SPEED": (5.0, REAL),
    "WP_SPEED": (5.0, REAL),
    "WP_RADIUS": (3.0, REAL),
    "TURN_RADIUS": (0.9, REAL),
    "SPEED_MAX": (0.0, REAL),
    "FS_ACTION": (2, INT8),          # Hold
    "FS_TIMEOUT": (1.5, REAL),
    "FS_GCS_ENABLE": (0, INT8),
    "FS_GCS_TIMEOUT": (5.0, REAL),
    "FS_OPTIONS": (0, INT32),
    "FENCE_ENABLE": (0, INT8),
    "FENCE_TYPE": (6, INT8),         # circle | polygon
    "FENCE_ACTION": (1, INT8),       # RTL, falling back to Hold
    "FENCE_RADIUS": (300.0, REAL),
    "FENCE_MARGIN": (2.0, REAL),
    "AVOID_ENABLE": (3, INT8),       # stop at fence | proximity
    "AVOID_MARGIN": (2.0, REAL),
    "ARMING_SKIPCHK": (0, INT32),
}

#: Rover's FailsafeAction (FS_ACTION, FENCE_ACTION)
FS_NONE, FS_RTL, FS_HOLD, FS_SMARTRTL, FS_SMARTRTL_HOLD, FS_TERMINATE, FS_LOITER_HOLD = range(7)
FS_OPTION_ACTIVE_IN_HOLD = 1
FENCE_TYPE_CIRCLE, FENCE_TYPE_POLYGON = 2, 4

#: REQUEST_DATA_STREAM ids -> the messages this simulator sends in that stream
STREAMS: dict[int, tuple[str, ...]] = {
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "MISSION_CURRENT", "GPS_RAW_INT",
                                          "FENCE_STATUS"),
    mav.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    mav.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mav.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    # SYSTEM_TIME: the autopilot's clock (boot time and UTC), in simulated time as SITL's
    mav.MAV_DATA_STREAM_EXTRA3: ("EKF_STATUS_REPORT", "SYSTEM_TIME"),
}
#: every streamed message, at ArduPilot's default 1 Hz until a client asks otherwise
DEFAULT_RATES: dict[str, float] = {name: 1.0 for names in STREAMS.values() for name in names}
MESSAGE_IDS: dict[int, str] = {getattr(mav, f"MAVLINK_MSG_ID_{name}"): name for name in DEFAULT_RATES}

FENCE_VERTEX_COMMANDS = (mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                         mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
FENCE_CIRCLE_COMMANDS = (mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                         mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)


def param_value(name: str, value: float) -> float:
    """`value` as ArduPilot stores it in the parameter's type (integers truncate)."""
    kind = PARAMETERS[name][1]
    return float(value) if kind == REAL else float(int(value))


def inside(point: tuple[float, float], polygon: list[tuple[float, float]]) -> bool:
    """Even-odd rule; `polygon` is a list of local (x, y) vertices."""
    x, y = point
    result = False
    n = len(polygon)
    for i in range(n):
        (x1, y1), (x2, y2) = polygon[i], polygon[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            result = not result
    return result


def ray_to_segment(origin, direction, a, b) -> float:
    """Distance along the unit `direction` from `origin` to segment a-b (inf when missed)."""
    ox, oy = origin
    dx, dy = direction
    ex, ey = b[0] - a[0], b[1] - a[1]
    denom = dx * ey - dy * ex
    if abs(denom) < 1e-12:
        return math.inf
    t = ((a[0] - ox) * ey - (a[1] - oy) * ex) / denom
    u = ((a[0] - ox) * dy - (a[1] - oy) * dx) / denom
    return t if t >= 0.0 and 0.0 <= u <= 1.0 else math.inf


def ray_to_circle(origin, direction, centre, radius) -> float:
    """Distance along the unit `direction` to the circle's boundary (inf when missed)."""
    fx, fy = origin[0] - centre[0], origin[1] - centre[1]
    b = fx * direction[0] + fy * direction[1]
    c = fx * fx + fy * fy - radius * radius
    disc = b * b - c
    if disc < 0:
        return math.inf
    root = math.sqrt(disc)
    hits = [t for t in (-b - root, -b + root) if t >= 0.0]
    return min(hits) if hits else math.inf


class Fence:
    """Inclusion/exclusion polygons and circles in local metres, as uploaded (mission type FENCE)."""

    def __init__(self, inclusions=(), exclusions=(), circles_in=(), circles_out=()):
        self.inclusions: list[list[tuple[float, float]]] = list(inclusions)
        self.exclusions: list[list[tuple[float, float]]] = list(exclusions)
        self.circles_in: list[tuple[tuple[float, float], float]] = list(circles_in)
        self.circles_out: list[tuple[tuple[float, float], float]] = list(circles_out)

    def empty(self) -> bool:
        return not (self.inclusions or self.exclusions or self.circles_in or self.circles_out)

    def breached(self, p: tuple[float, float]) -> bool:
        """Outside an inclusion or inside an exclusion (AC_PolyFence_loader::breached)."""
        if any(not inside(p, poly) for poly in self.inclusions):
            return True
        if any(inside(p, poly) for poly in self.exclusions):
            return True
        if any(math.dist(p, c) > r for c, r in self.circles_in):
            return True
        return any(math.dist(p, c) < r for c, r in self.circles_out)

    def distance_ahead(self, p: tuple[float, float], direction: tuple[float, float]) -> float:
        """Distance along `direction` to the first fence boundary (inf when none is ahead)."""
        best = math.inf
        for poly in self.inclusions + self.exclusions:
            for i in range(len(poly)):
                best = min(best, ray_to_segment(p, direction, poly[i], poly[(i + 1) % len(poly)]))
        for c, r in self.circles_in + self.circles_out:
            best = min(best, ray_to_circle(p, direction, c, r))
        return best
