"""QGroundControl mission files (`.plan`, JSON) for waypoints the ground station computed.

The format is QGroundControl's plan file, version 1: a mission of SimpleItems, each a
MAV_CMD_NAV_WAYPOINT (16) in MAV_FRAME_GLOBAL_RELATIVE_ALT (3) with params
[hold, acceptance radius, pass radius, yaw, lat, lon, alt]; the planned home position;
an empty geofence and no rally points. Vehicle type ground rover, ArduPilot firmware.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable, Sequence

__all__ = ["plan_document", "write_plan"]

MAV_CMD_NAV_WAYPOINT = 16
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_TYPE_GROUND_ROVER = 10


def _triple(p: Sequence[float], alt: float, what: str) -> tuple[float, float, float]:
    if len(p) not in (2, 3):
        raise ValueError(f"{what}: expected (lat, lon) or (lat, lon, alt), got {p!r}")
    lat, lon = float(p[0]), float(p[1])
    a = float(p[2]) if len(p) == 3 else alt
    if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(a)) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise ValueError(f"{what}: not a valid position {p!r}")
    return lat, lon, a


def plan_document(latlons: Iterable[Sequence[float]], home: Sequence[float], alt: float = 0.0,
                  speed: float = 1.0) -> dict:
    """The plan as a dict: one waypoint per (lat, lon[, alt]) in ``latlons``, in order.

    Altitudes are relative to home (0 for a ground rover); ``speed`` (m/s) is the cruise speed.
    """
    items = []
    for i, p in enumerate(latlons):
        lat, lon, a = _triple(p, alt, f"waypoint {i}")
        items.append({
            "type": "SimpleItem",
            "autoContinue": True,
            "command": MAV_CMD_NAV_WAYPOINT,
            "doJumpId": i + 1,
            "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT,
            "params": [0, 0, 0, None, lat, lon, a],
            "AMSLAltAboveTerrain": None,
            "Altitude": a,
            "AltitudeMode": 1,
        })
    hlat, hlon, halt = _triple(home, alt, "home")
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "sightlink",
        "mission": {
            "version": 2,
            "firmwareType": MAV_AUTOPILOT_ARDUPILOTMEGA,
            "vehicleType": MAV_TYPE_GROUND_ROVER,
            "cruiseSpeed": speed,
            "hoverSpeed": speed,
            "items": items,
            "plannedHomePosition": [hlat, hlon, halt],
        },
        "geoFence": {"version": 2, "circles": [], "polygons": []},
        "rallyPoints": {"version": 2, "points": []},
    }


def write_plan(path, latlons: Iterable[Sequence[float]], home: Sequence[float], alt: float = 0.0,
               speed: float = 1.0) -> None:
    """Write a QGroundControl `.plan` file; raises OSError when the file cannot be written."""
    doc = plan_document(latlons, home, alt=alt, speed=speed)
    Path(path).write_text(json.dumps(doc, indent=2) + "\n")
