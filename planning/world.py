"""The world: a boundary polygon with polygonal obstacles, in a local metric frame.

Free space E is the closed boundary polygon minus the interiors of the obstacles
(dissertation §2.3 and §3.3): a point on an obstacle's edge is free, a point strictly
inside an obstacle is not. Coordinates are metres, x east and y north, with an optional
geographic origin that maps them to WGS84 through a local tangent plane.

Worlds are built by :meth:`World.from_polygons`, which validates (closed, valid rings,
obstacles inside the boundary, finite numbers) and raises :class:`SightlinkError` naming the
bad obstacle; the file formats (GeoJSON, ROS map_server, built-in names) are read by
:mod:`planning.loaders`. Overlapping obstacles are merged, so the obstacles of a World have disjoint interiors.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, mapping
from shapely.geometry.polygon import orient
from shapely.validation import explain_validity

from planning.errors import SightlinkError

__all__ = [
    "Origin",
    "World",
    "as_points",
    "inflate",
    "polygons_of",
    "require_free",
]

# WGS84 ellipsoid
_A = 6378137.0
_F = 1 / 298.257223563
_E2 = _F * (2 - _F)

#: geometric tolerance, relative to the world's extent
REL_TOL = 1e-9


@dataclass(frozen=True)
class Origin:
    """Geographic position of the local frame's (0, 0): degrees and metres above the ellipsoid."""

    lat: float
    lon: float
    alt: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat) and math.isfinite(self.lon) and math.isfinite(self.alt)):
            raise SightlinkError(f"origin has a non-finite value: {self.lat}, {self.lon}, {self.alt}")
        if not (-90 < self.lat < 90 and -180 <= self.lon <= 180):
            raise SightlinkError(f"origin lat/lon out of range: {self.lat}, {self.lon}")

    @functools.cached_property
    def _scale(self) -> tuple[float, float]:
        """Metres per degree of latitude and of longitude at the origin (radii of curvature)."""
        phi = math.radians(self.lat)
        w = math.sqrt(1 - _E2 * math.sin(phi) ** 2)
        meridian = _A * (1 - _E2) / w**3
        normal = _A / w
        return math.radians(meridian + self.alt), math.radians((normal + self.alt) * math.cos(phi))

    def to_geo(self, xy: np.ndarray) -> np.ndarray:
        """Local (x east, y north) metres → (lat, lon) degrees, on the tangent plane."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        m_lat, m_lon = self._scale
        return np.column_stack([self.lat + xy[:, 1] / m_lat, self.lon + xy[:, 0] / m_lon])

    def from_geo(self, latlon: np.ndarray) -> np.ndarray:
        """(lat, lon) degrees → local (x east, y north) metres; inverse of :meth:`to_geo`."""
        ll = np.asarray(latlon, dtype=float).reshape(-1, 2)
        m_lat, m_lon = self._scale
        return np.column_stack([(ll[:, 1] - self.lon) * m_lon, (ll[:, 0] - self.lat) * m_lat])


@dataclass(frozen=True, eq=False)
class World:
    """Boundary and obstacles; the obstacles are merged, valid and inside the boundary.

    Use the loaders of :mod:`planning.loaders` (``load_world``, ``world_from_geojson``,
    ``world_from_map_server``) or :meth:`from_polygons`; they validate. Derived arrays are computed once, on first use.
    """

    boundary: Polygon
    obstacles: tuple[Polygon, ...] = ()
    obstacle_properties: tuple[dict, ...] = ()
    origin: Origin | None = None
    name: str = "world"
    _props: dict = field(default_factory=dict, repr=False)

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_polygons(
        cls,
        boundary: Polygon,
        obstacles: Iterable[Polygon] = (),
        properties: Sequence[dict] | None = None,
        origin: Origin | None = None,
        name: str = "world",
        labels: Sequence[str] | None = None,
    ) -> "World":
        """Validate and merge. `labels` name the obstacles in error messages."""
        obstacles = list(obstacles)
        properties = list(properties) if properties is not None else [{} for _ in obstacles]
        labels = list(labels) if labels is not None else [f"obstacle {i}" for i in range(len(obstacles))]
        _check_polygon(boundary, "boundary")
        # holes of the boundary are obstacles: one representation of blocked space
        outer = Polygon(boundary.exterior)
        for k, hole in enumerate(boundary.interiors):
            obstacles.append(Polygon(hole))
            properties.append({})
            labels.append(f"boundary hole {k}")
        parts: list[Polygon] = []
        part_props: list[dict] = []
        for ob, props, label in zip(obstacles, properties, labels):
            _check_polygon(ob, label)
            if not outer.covers(ob):
                raise SightlinkError(f"{label} lies (partly) outside the boundary")
            for poly in polygons_of(ob):
                parts.append(poly)
                part_props.append(dict(props))
        merged, merged_props = _merge(parts, part_props)
        return cls(
            boundary=orient(outer, 1.0),
            obstacles=tuple(orient(p, 1.0) for p in merged),
            obstacle_properties=tuple(merged_props),
            origin=origin,
            name=name,
        )

    # ---------------------------------------------------------------- derived data
    @functools.cached_property
    def free_space(self):
        """E = boundary minus obstacle interiors (a shapely Polygon or MultiPolygon)."""
        if not self.obstacles:
            return self.boundary
        return shapely.difference(self.boundary, shapely.union_all(self.obstacles))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return tuple(self.boundary.bounds)  # type: ignore[return-value]

    @functools.cached_property
    def tol(self) -> float:
        """Points within `tol` metres of an edge are on it (1e-9 of the world's extent)."""
        x0, y0, x1, y1 = self.bounds
        return REL_TOL * max(x1 - x0, y1 - y0, 1.0)

    @functools.cached_property
    def _rings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Edges with the blocked side on the left, and each edge's ring neighbours."""
        rings = [np.asarray(self.boundary.exterior.coords)[::-1]]  # CW: outside on the left
        for ob in self.obstacles:
            rings.append(np.asarray(ob.exterior.coords))  # CCW: interior on the left
            rings.extend(np.asarray(h.coords) for h in ob.interiors)  # CW: obstacle on the left
        edges, nxt, prv = [], [], []
        base = 0
        for ring in rings:
            pts = _dedupe_ring(ring[:-1])
            n = len(pts)
            edges.append(np.stack([pts, np.roll(pts, -1, axis=0)], axis=1))
            idx = np.arange(n)
            nxt.append(base + (idx + 1) % n)
            prv.append(base + (idx - 1) % n)
            base += n
        return np.concatenate(edges), np.concatenate(nxt), np.concatenate(prv)

    @property
    def edges(self) -> np.ndarray:
        """(E, 2, 2) ring edges (start, end), blocked side (obstacle or outside) on the left."""
        return self._rings[0]

    @property
    def edge_next(self) -> np.ndarray:
        return self._rings[1]

    @property
    def edge_prev(self) -> np.ndarray:
        return self._rings[2]

    @property
    def vertices(self) -> np.ndarray:
        """(V, 2) ring vertices; vertex k starts edge k."""
        return self._rings[0][:, 0]

    @functools.cached_property
    def obstacle_edge_owner(self) -> np.ndarray:
        """(E,) index of the obstacle that owns each edge; -1 for boundary edges."""
        owner = [np.full(len(_dedupe_ring(np.asarray(self.boundary.exterior.coords)[:-1])), -1)]
        for i, ob in enumerate(self.obstacles):
            for ring in [ob.exterior, *ob.interiors]:
                owner.append(np.full(len(_dedupe_ring(np.asarray(ring.coords)[:-1])), i))
        return np.concatenate(owner)

    @functools.cached_property
    def digest(self) -> str:
        """A short hash of the geometry, to tell whether saved results belong to this world."""
        h = hashlib.sha256(np.ascontiguousarray(self.edges).tobytes())
        return h.hexdigest()[:16]

    # ---------------------------------------------------------------- queries
    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) True where a point lies in closed free space (within `tol`)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        finite = np.isfinite(pts).all(axis=1)
        x, y = np.where(finite, pts[:, 0], 0.0), np.where(finite, pts[:, 1], 0.0)
        inside = shapely.intersects_xy(self.free_space, x, y)
        # only a point within tol of the bounding box can be within tol of free space; the
        # distance of one far off (1e308) would overflow
        x0, y0, x1, y1 = self.bounds
        t = self.tol
        near = ~inside & finite & (x >= x0 - t) & (x <= x1 + t) & (y >= y0 - t) & (y <= y1 + t)
        if near.any():
            d = shapely.distance(self.free_space, shapely.points(pts[near]))
            inside[np.flatnonzero(near)] = d <= self.tol
        return inside & finite

    def obstacle_index(self, points: np.ndarray) -> np.ndarray:
        """(N,) index of the obstacle whose interior holds each point, -1 where none does."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        out = np.full(len(pts), -1, dtype=np.int64)
        for i, ob in enumerate(self.obstacles):
            hit = shapely.contains_xy(ob, pts[:, 0], pts[:, 1]) & (out < 0)
            out[hit] = i
        return out

    def to_geo(self, xy: np.ndarray) -> np.ndarray:
        """Local metres → (lat, lon) degrees; needs the world's origin."""
        return self._need_origin().to_geo(xy)

    def from_geo(self, latlon: np.ndarray) -> np.ndarray:
        """(lat, lon) degrees → local metres; needs the world's origin."""
        return self._need_origin().from_geo(latlon)

    def _need_origin(self) -> Origin:
        if self.origin is None:
            raise SightlinkError(f"world '{self.name}' has no geographic origin (add 'origin' to its properties)")
        return self.origin

    def to_geojson(self) -> dict:
        """The GeoJSON FeatureCollection that :meth:`from_geojson` reads back."""
        feats = [{"type": "Feature", "properties": {"role": "boundary"}, "geometry": mapping(self.boundary)}]
        for ob, props in zip(self.obstacles, self.obstacle_properties):
            feats.append({"type": "Feature", "properties": {"role": "obstacle", **props}, "geometry": mapping(ob)})
        out: dict[str, Any] = {"type": "FeatureCollection", "features": feats, "properties": {"name": self.name}}
        if self.origin is not None:
            out["properties"]["origin"] = {"lat": self.origin.lat, "lon": self.origin.lon, "alt": self.origin.alt}
        return json.loads(json.dumps(out))  # tuples → lists


# -------------------------------------------------------------------- loading


def as_points(value: Any, what: str = "point") -> np.ndarray:
    """`value` as a finite (N, 2) float array, or a SightlinkError naming `what`."""
    try:
        pts = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SightlinkError(f"{what}: not a list of x, y coordinates") from None
    if pts.ndim == 1 and pts.size == 2:
        pts = pts.reshape(1, 2)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise SightlinkError(f"{what}: expected x, y pairs, got shape {pts.shape}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SightlinkError(f"{what} {i} has a non-finite coordinate: {pts[i].tolist()}")
    return pts


def require_free(world: World, points: Any, what: str = "point") -> np.ndarray:
    """The points as an (N, 2) array; SightlinkError naming the first one outside free space."""
    pts = as_points(points, what)
    ok = world.contains(pts)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        x, y = pts[i]
        where = "inside an obstacle" if world.obstacle_index(pts[i : i + 1])[0] >= 0 else "outside the boundary"
        label = what if len(pts) == 1 else f"{what} {i}"
        raise SightlinkError(f"{label} at ({x:g}, {y:g}) is not in free space: it is {where} of world '{world.name}'")
    return pts


def inflate(world: World, clearance: float, *, inscribed: bool = False) -> World:
    """The world a disc of radius `clearance` sees as a point: obstacles grown and the
    boundary shrunk by it (configuration space), with mitred corners, which overshoot and so
    keep at least `clearance` everywhere. Where the shrunk boundary splits, the largest piece
    is kept. `inscribed`: corners bevelled by chords inscribed in the arcs (one chord a right
    angle, so up to 29 % short of the clearance at a corner): a path of a disc that keeps the
    clearance is free in this world, so its shortest paths are lower bounds of such paths.
    """
    if not (math.isfinite(clearance) and clearance >= 0):
        raise SightlinkError(f"clearance must be a finite number >= 0, got {clearance}")
    if clearance == 0:
        return world
    style = dict(join_style="round", quad_segs=1) if inscribed else dict(join_style="mitre")
    boundary = polygons_of(world.boundary.buffer(-clearance, **style))
    if not boundary:
        raise SightlinkError(f"world '{world.name}' has no room for a vehicle of clearance {clearance:g} m")
    inner = max(boundary, key=lambda p: p.area)
    grown = [shapely.intersection(ob.buffer(clearance, **(style if inscribed else dict(style, mitre_limit=2.0))), inner)
             for ob in world.obstacles]
    parts = [(p, props) for g, props in zip(grown, world.obstacle_properties) for p in polygons_of(g) if p.area > 0]
    return World.from_polygons(inner, [p for p, _ in parts], [props for _, props in parts],
                               origin=world.origin, name=f"{world.name}+{clearance:g}m")


# -------------------------------------------------------------------- helpers
def _check_polygon(poly: Any, label: str) -> None:
    if not isinstance(poly, (Polygon, MultiPolygon)):
        raise SightlinkError(f"{label}: not a polygon")
    coords = shapely.get_coordinates(poly)
    if not np.isfinite(coords).all():
        raise SightlinkError(f"{label}: non-finite coordinate")
    if not poly.is_valid:
        reason = explain_validity(poly)
        kind = "self-intersecting ring" if "Self-intersection" in reason or "Ring Self" in reason else "invalid polygon"
        raise SightlinkError(f"{label}: {kind} ({reason})")
    if poly.is_empty or poly.area <= 0:
        raise SightlinkError(f"{label}: polygon has no area")


def polygons_of(geom) -> list[Polygon]:
    """The polygons of area > 0 of any geometry: itself, a MultiPolygon's parts, a collection's
    polygonal parts (nested collections too); lines and points are dropped."""
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom] if geom.area > 0 else []
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in polygons_of(g)]
    return []


def _merge(parts: list[Polygon], props: list[dict]) -> tuple[list[Polygon], list[dict]]:
    """Union overlapping obstacles; a merged obstacle keeps the largest of each numeric property."""
    if not parts:
        return [], []
    merged = polygons_of(shapely.union_all(parts))
    if len(merged) == len(parts):
        return parts, props  # nothing overlapped: keep the input order and properties
    tree = shapely.STRtree(parts)
    out_props = []
    for m in merged:
        members = [int(i) for i in tree.query(m, predicate="intersects") if parts[int(i)].intersection(m).area > 0]
        combined: dict = {}
        for i in members:
            for k, v in props[i].items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and isinstance(combined.get(k), (int, float)):
                    combined[k] = max(combined[k], v)
                else:
                    combined.setdefault(k, v)
        out_props.append(combined)
    return merged, out_props


def _dedupe_ring(pts: np.ndarray) -> np.ndarray:
    """Drop repeated consecutive vertices of an open ring (they make zero-length edges)."""
    keep = np.any(pts != np.roll(pts, 1, axis=0), axis=1)
    return pts[keep] if keep.any() else pts[:1]
