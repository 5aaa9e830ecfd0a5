"""Local tangent plane ↔ WGS84: the map from a world's metric frame to latitude/longitude.

Problem: a world is drawn in a local metric frame (x east, y north, metres) anchored at an
origin (lat0, lon0); autopilots and GPS speak WGS84 degrees. For the few kilometres a ground
fleet spans, the local tangent plane with the ellipsoid's radii of curvature at the origin
(meridian radius M, prime-vertical radius N) is accurate to centimetres:

    x = (lon - lon0) · N · cos(lat0),     y = (lat - lat0) · M

with M = a(1-e²)/(1-e² sin² lat0)^{3/2} and N = a/(1-e² sin² lat0)^{1/2} (WGS84 a, e²).
The error grows with the square of the distance from the origin (≈ 1 cm at 1 km).
Both maps are affine, so each is the other's exact inverse. O(N) for N points, vectorised.

Functions take the origin's latitude and longitude as numbers so that any origin type
(e.g. `planning.world.Origin`) can use them; `planning` keeps no state here.
"""

from __future__ import annotations

import math

import numpy as np

from planning.errors import SightlinkError

#: WGS84 semi-major axis (m) and first eccentricity squared
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def radii(lat0: float) -> tuple[float, float]:
    """Metres per radian of latitude (M) and of longitude (N·cos lat0) at latitude `lat0`."""
    phi = math.radians(lat0)
    w = 1.0 - WGS84_E2 * math.sin(phi) ** 2
    m = WGS84_A * (1.0 - WGS84_E2) / w ** 1.5
    n = WGS84_A / math.sqrt(w)
    return m, n * math.cos(phi)


def _check_origin(lat0: float, lon0: float) -> None:
    if not (math.isfinite(lat0) and math.isfinite(lon0)) or abs(lat0) >= 89.0 or abs(lon0) > 180.0:
        raise SightlinkError(f"origin must be a finite latitude in (-89, 89) and longitude in "
                             f"[-180, 180], got ({lat0}, {lon0})")


def to_geo(lat0: float, lon0: float, xy) -> np.ndarray:
    """Local (x east, y north) metres → (lat, lon) degrees; `xy` is (2,) or (N, 2).

    Returns an array of the same shape. Raises `SightlinkError` for a bad origin.
    """
    _check_origin(lat0, lon0)
    p = np.asarray(xy, dtype=float)
    m, n_cos = radii(lat0)
    lat = lat0 + np.degrees(p[..., 1] / m)
    lon = lon0 + np.degrees(p[..., 0] / n_cos)
    lon = (lon + 180.0) % 360.0 - 180.0
    return np.stack([lat, lon], axis=-1)


def from_geo(lat0: float, lon0: float, latlon) -> np.ndarray:
    """(lat, lon) degrees → local (x east, y north) metres; `latlon` is (2,) or (N, 2)."""
    _check_origin(lat0, lon0)
    g = np.asarray(latlon, dtype=float)
    m, n_cos = radii(lat0)
    dlon = (g[..., 1] - lon0 + 180.0) % 360.0 - 180.0  # across the antimeridian too
    x = np.radians(dlon) * n_cos
    y = np.radians(g[..., 0] - lat0) * m
    return np.stack([x, y], axis=-1)
