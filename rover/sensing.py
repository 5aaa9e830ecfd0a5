"""What a rover sees, from geometry, when it has no camera (or for what its camera cannot see).

Problem: a rover knows its own position, the world, the latest positions its peers and the
units announce (vehicle states and unit beacons, each with the time it was heard), and maybe
what its camera detected. Which vehicles and units are in its line of sight now?

Geometry answers with the world's line of sight (`planning.visibility.visible`, within the
sensing range) from the announced positions, ignoring reports older than `max_age_s` (a
unit that stopped beaconing is not seen). Camera detections, when present, are merged in:
a unit the camera sees is seen even if its beacon is late. One vectorised LoS call per
update: O((n + m) · E) for n vehicles, m units and E obstacle edges.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from planning.visibility import visible
from planning.world import World

__all__ = ["Sighting", "SeenSets", "seen_from_geometry"]


@dataclass(frozen=True)
class Sighting:
    """A peer's announced position (`x`, `y` in the world's frame) heard at `heard_s` (monotonic)."""

    x: float
    y: float
    heard_s: float


@dataclass(frozen=True)
class SeenSets:
    """The ids in line of sight, sorted."""

    vehicles: tuple[int, ...]
    units: tuple[int, ...]


def seen_from_geometry(world: World, me: tuple[float, float] | None, vehicles: Mapping[int, Sighting],
                       units: Mapping[int, Sighting], now_s: float, *, max_age_s: float = 3.0,
                       range_m: float | None = None, camera_units: Iterable[int] = ()) -> SeenSets:
    """The vehicles and units this rover sees at `me` (None: no position, so nothing but the camera).

    `vehicles` must not hold this rover itself. Reports older than `max_age_s`, and positions
    outside free space, are not seen.
    """
    camera = set(camera_units)
    if me is None or not np.all(np.isfinite(me)):
        return SeenSets((), tuple(sorted(camera)))
    fresh = [(kind, i, s) for kind, table in (("v", vehicles), ("u", units)) for i, s in table.items()
             if now_s - s.heard_s <= max_age_s and np.isfinite(s.x) and np.isfinite(s.y)]
    if not fresh:
        return SeenSets((), tuple(sorted(camera)))
    # `visible` is False wherever an end lies outside free space
    sees = visible(world, np.array([me], float), np.array([[s.x, s.y] for _, _, s in fresh]), range=range_m)[0]
    seen_v = sorted(i for (kind, i, _), ok in zip(fresh, sees) if ok and kind == "v")
    seen_u = sorted({i for (kind, i, _), ok in zip(fresh, sees) if ok and kind == "u"} | camera)
    return SeenSets(tuple(seen_v), tuple(seen_u))
