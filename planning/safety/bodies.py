"""Bodies on a construction site: equipment footprints, crane hooks and workers (§4.3.2).

A body is a rectangle (a truck: length × width centred on its pose, long side along the
heading) or a disc (a crane's hook with its bucket, a worker). Three views of one body:

- :func:`polygons`: exact shapely footprints, for pictures and for independent checks;
- :func:`distances`: exact point-to-footprint distances, vectorised (eq. 4.7's d);
- :func:`cover`: discs that cover the footprint (a rectangle by ceil(L/W) discs along its
  axis), which the coordinator tests pairwise: discs apart imply footprints apart, so a
  schedule that keeps the covers apart keeps the bodies apart.

All functions take poses as an (P, 3) array of (x, y, yaw) and cost O(P) numpy work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

__all__ = ["Shape", "cover", "distances", "polygons", "pair_distances"]


@dataclass(frozen=True)
class Shape:
    """A rectangle (``length`` × ``width``) or, with ``width`` = 0, a disc of radius ``length``."""

    length: float
    width: float = 0.0

    @property
    def is_disc(self) -> bool:
        return self.width == 0.0

    @property
    def radius(self) -> float:
        """Radius of the smallest disc about the pose that holds the body."""
        return self.length if self.is_disc else 0.5 * math.hypot(self.length, self.width)

    def cover_layout(self) -> tuple[np.ndarray, float]:
        """Offsets of the covering discs along the heading (k,) and their common radius."""
        if self.is_disc:
            return np.zeros(1), self.length
        k = max(1, math.ceil(self.length / self.width))
        off = -self.length / 2 + (np.arange(k) + 0.5) * self.length / k
        return off, math.hypot(self.length / (2 * k), self.width / 2)


def cover(shape: Shape, poses: np.ndarray, margin: float = 0.0) -> tuple[np.ndarray, float]:
    """Disc centres (P, k, 2) covering the body at each pose, and the discs' radius + margin."""
    poses = np.asarray(poses, float).reshape(-1, 3)
    off, r = shape.cover_layout()
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    centres = np.stack([poses[:, None, 0] + off[None, :] * c[:, None],
                        poses[:, None, 1] + off[None, :] * s[:, None]], axis=-1)
    return centres, r + margin


def polygons(shape: Shape, poses: np.ndarray) -> np.ndarray:
    """Footprints (P,) as shapely geometries (discs as 64-gons that hold the circle)."""
    poses = np.asarray(poses, float).reshape(-1, 3)
    if shape.is_disc:
        return shapely.buffer(shapely.points(poses[:, :2]), shape.length / math.cos(math.pi / 64), quad_segs=16)
    hl, hw = shape.length / 2, shape.width / 2
    corners = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    x = poses[:, None, 0] + corners[None, :, 0] * c[:, None] - corners[None, :, 1] * s[:, None]
    y = poses[:, None, 1] + corners[None, :, 0] * s[:, None] + corners[None, :, 1] * c[:, None]
    return shapely.polygons(np.stack([x, y], axis=-1))


def distances(shape: Shape, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (N, P) from each point to the footprint at each pose (0 inside)."""
    poses = np.asarray(poses, float).reshape(-1, 3)
    pts = np.asarray(points, float).reshape(-1, 2)
    dx = pts[:, None, 0] - poses[None, :, 0]
    dy = pts[:, None, 1] - poses[None, :, 1]
    if shape.is_disc:
        return np.maximum(np.hypot(dx, dy) - shape.length, 0.0)
    c, s = np.cos(poses[:, 2])[None, :], np.sin(poses[:, 2])[None, :]
    u = np.abs(c * dx + s * dy) - shape.length / 2
    v = np.abs(-s * dx + c * dy) - shape.width / 2
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))


def pair_distances(geoms: np.ndarray) -> np.ndarray:
    """Distances between every pair i < j of footprints (shapely, exact), flattened."""
    n = len(geoms)
    if n < 2:
        return np.zeros(0)
    i, j = np.triu_indices(n, 1)
    return shapely.distance(geoms[i], geoms[j])
