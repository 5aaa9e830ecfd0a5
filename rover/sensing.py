"""What a rover sees: from its camera rig where the rig looks, from geometry everywhere else.

Problem: a rover knows its own position, the world, the latest positions its peers and the
units announce (vehicle states and unit beacons, each with the time it was heard), and maybe
what its camera detected. Which vehicles and units are in its line of sight now?

Geometry answers with the world's line of sight (`planning.visibility.visible`, within the
sensing range) from the announced positions, ignoring reports older than `max_age_s` (a
unit that stopped beaconing is not seen). Camera detections, when present, are merged in:
a unit the camera sees is seen even if its beacon is late.

A camera rig (`Rig`: one or more cameras, each with its mount yaw, field of view and the
range within which its detections are trusted) has a *footprint*: the sectors it looks into
from the rover's pose. Where the rig looks, a unit is seen only if a camera detects it (the
camera is the line-of-sight sensor there); where it does not look, geometry on the beacons
answers. So a forward camera does not make the rover blind behind itself, and a rover with
four cameras all round relies on detection alone within their range. `SeenSets.by_camera`
says which units the cameras gave.

A camera's range, unless configured, is where a marker facing it still spans
`rover.markers.MARKER_MIN_PX` pixels (`rover.markers.marker_range_m`): measured on rendered frames at random bearings and
marker yaws, the ArUco detector finds a marker within that range in 97-98 % of the frames (and
a sighting is held for a few frames), so inside the footprint detection and true line of sight
agree; farther out a camera that is trusted would call visible units unseen.

One vectorised LoS call per update: O((n + m) · E) for n vehicles, m units and E obstacle edges.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from planning.visibility import visible
from planning.world import World

__all__ = ["Rig", "Sighting", "SeenSets", "seen_from_geometry", "sighted_at"]



@dataclass(frozen=True)
class Sighting:
    """A peer's announced position (`x`, `y` in the world's frame) heard at `heard_s` (monotonic)."""

    x: float
    y: float
    heard_s: float


@dataclass(frozen=True)
class SeenSets:
    """The ids in line of sight, sorted; `by_camera` the units among them a camera detected."""

    vehicles: tuple[int, ...]
    units: tuple[int, ...]
    by_camera: tuple[int, ...] = ()


@dataclass(frozen=True)
class Rig:
    """Where a rover's cameras look: each camera's mount yaw from the heading (degrees, ENU) and
    horizontal field of view (degrees), and the range (metres) within which its detections count."""

    yaws_deg: tuple[float, ...]
    hfovs_deg: tuple[float, ...]
    ranges_m: tuple[float, ...]

    def __post_init__(self) -> None:
        if not len(self.yaws_deg) == len(self.hfovs_deg) == len(self.ranges_m) or not self.yaws_deg:
            raise ValueError("a rig has one field of view and range per camera, and at least one camera")
        if not all(0 < f <= 360 for f in self.hfovs_deg) or not all(r > 0 for r in self.ranges_m):
            raise ValueError("fields of view must be in (0, 360] degrees and the range > 0")

    def covers(self, x: float, y: float, yaw: float, points) -> np.ndarray:
        """(k,) True where a point lies in the footprint of the rig at pose (x, y, yaw radians)."""
        p = np.asarray(points, float).reshape(-1, 2)
        d = p - (x, y)
        dist = np.hypot(d[:, 0], d[:, 1])
        bearing = np.degrees(np.arctan2(d[:, 1], d[:, 0]) - yaw)
        out = np.zeros(len(p), bool)
        for mount, fov, reach in zip(self.yaws_deg, self.hfovs_deg, self.ranges_m):
            off = (bearing - mount + 180.0) % 360.0 - 180.0
            out |= (np.abs(off) <= fov / 2) & (dist <= reach)
        return out


def seen_from_geometry(world: World, me: tuple[float, float] | None, vehicles: Mapping[int, Sighting],
                       units: Mapping[int, Sighting], now_s: float, *, max_age_s: float = 3.0,
                       range_m: float | None = None, camera_units: Iterable[int] = (),
                       rig: Rig | None = None, yaw: float | None = None) -> SeenSets:
    """The vehicles and units this rover sees at `me` (None: no position, so nothing but the camera).

    `vehicles` must not hold this rover itself. Reports older than `max_age_s`, and positions
    outside free space, are not seen. With a `rig` and the rover's `yaw` (radians), a unit whose
    announced position lies in the rig's footprint is seen only if it is in `camera_units`
    (without a yaw nobody knows where the cameras look: geometry answers everywhere).
    """
    camera = set(camera_units)
    cam = tuple(sorted(camera))
    if me is None or not np.all(np.isfinite(me)):
        return SeenSets((), cam, cam)
    fresh = [(kind, i, s) for kind, table in (("v", vehicles), ("u", units)) for i, s in table.items()
             if now_s - s.heard_s <= max_age_s and np.isfinite(s.x) and np.isfinite(s.y)]
    if not fresh:
        return SeenSets((), cam, cam)
    where = np.array([[s.x, s.y] for _, _, s in fresh])
    # `visible` is False wherever an end lies outside free space
    sees = visible(world, np.array([me], float), where, sight_range=range_m)[0]
    if rig is not None and yaw is not None and np.isfinite(yaw):
        looked = rig.covers(me[0], me[1], yaw, where)
        sees = sees & ~(looked & np.array([kind == "u" for kind, _, _ in fresh]))
    seen_v = sorted(i for (kind, i, _), ok in zip(fresh, sees) if ok and kind == "v")
    seen_u = sorted({i for (kind, i, _), ok in zip(fresh, sees) if ok and kind == "u"} | camera)
    return SeenSets(tuple(seen_v), tuple(seen_u), cam)


def sighted_at(pose: tuple[float, float, float], mount_yaw_deg: float, bearing_deg: float,
               range_m: float) -> tuple[float, float]:
    """Where a camera detection puts a unit in the world: the rover's pose (x, y, yaw radians),
    the camera's mount yaw and the detection's bearing (degrees, positive to the left) and range."""
    yaw = pose[2] + math.radians(mount_yaw_deg + bearing_deg)
    return (pose[0] + range_m * math.cos(yaw), pose[1] + range_m * math.sin(yaw))
