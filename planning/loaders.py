"""Worlds from files: GeoJSON, ROS ``map_server`` maps, and the built-in names.

Problem: turn a user's file into a validated :class:`planning.world.World`, or one
:class:`SightlinkError` naming the bad feature or field. Files are read through
:mod:`planning.inputs` (regular files only, bounded size and nesting); every coordinate must be
finite and within :data:`MAX_COORD` metres of the frame's origin (a local metric frame; the
Earth is 4·10⁷ m round); the total vertex count and a map image's cell count are checked
before any geometry is built, and refused above a limit with :class:`TooLarge` naming the
parameter that lifts it (``max_vertices``, ``max_cells``).

Cost: O(V log V) for V vertices (validation and the union of overlapping obstacles); a
map_server image of C cells costs O(C) for its contours. Worlds are the input of every
chapter of the dissertation (§2.3, §3.3).

- GeoJSON: a FeatureCollection whose features carry ``"role": "boundary"`` (exactly one
  Polygon) or ``"role": "obstacle"`` (Polygon or MultiPolygon; other properties, such as
  ``attenuation_db_per_m``, travel with the obstacle); the collection's ``properties`` may hold
  ``"origin": {"lat": .., "lon": .., "alt": ..}`` (or ``[lat, lon, alt]``);
- ROS ``map_server`` maps: a YAML file naming a PGM/PNG occupancy image, its resolution, origin
  and thresholds; occupied (and unknown) cells become obstacle polygons through OpenCV contours;
- built-in names: ``field``, ``urban`` and ``cluttered`` (see :func:`builtin_worlds`).
"""

from __future__ import annotations

import functools
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry import MultiPolygon, Polygon, shape

from planning import inputs
from planning.errors import SightlinkError, TooLarge
from planning.extras import need
from planning.world import Origin, World, polygons_of

__all__ = [
    "MAX_CELLS",
    "MAX_COORD",
    "MAX_FILE_BYTES",
    "MAX_VERTICES",
    "builtin_worlds",
    "load_world",
    "world_from_geojson",
    "world_from_map_server",
]

#: largest world or map file read, in bytes
MAX_FILE_BYTES = 64 << 20
#: most vertices a world may have (visibility and LoS work grow with it)
MAX_VERTICES = 200_000
#: most cells a map_server image may have (4096 × 4096)
MAX_CELLS = 1 << 24
#: largest |coordinate| in metres of a local frame
MAX_COORD = 1e9

_BUILTIN = {"field": "field.geojson", "urban": "urban.geojson", "cluttered": "cluttered.geojson"}


def builtin_worlds() -> list[str]:
    """Names of the worlds shipped with sightlink."""
    return sorted(_BUILTIN)


def load_world(spec: str | os.PathLike, *, max_vertices: int = MAX_VERTICES, max_cells: int = MAX_CELLS) -> World:
    """A built-in world by name, a GeoJSON file, or a ROS map_server YAML file (``.yaml``/``.yml``).

    Raises
    ------
    SightlinkError
        the file is missing, not a regular file, too big, malformed, or its geometry invalid.
    TooLarge
        more than `max_vertices` vertices, or a map image of more than `max_cells` cells.
    """
    spec = os.fspath(spec)
    if spec in _BUILTIN:
        return _builtin(spec)
    path = Path(spec)
    if not os.path.lexists(path):
        raise SightlinkError(f"world {spec}: no such file, and not a built-in world ({', '.join(builtin_worlds())})")
    try:
        st = path.stat()
    except OSError:
        st = None
    key = (str(path.resolve()), st.st_mtime_ns if st else 0, st.st_size if st else 0, max_vertices, max_cells)
    return _load_cached(*key)


@functools.lru_cache(maxsize=32)
def _load_cached(path: str, mtime_ns: int, size: int, max_vertices: int, max_cells: int) -> World:
    if Path(path).suffix.lower() in (".yaml", ".yml"):
        return world_from_map_server(path, max_cells=max_cells, max_vertices=max_vertices)
    return world_from_geojson(path, max_vertices=max_vertices)


@functools.lru_cache(maxsize=None)
def _builtin(spec: str) -> World:
    text = resources.files("planning").joinpath("data", _BUILTIN[spec]).read_text()
    return world_from_geojson(inputs.loads_json(text, what=f"world {spec}"), name=spec)


# ------------------------------------------------------------------------ GeoJSON
def world_from_geojson(obj: dict | str | os.PathLike, name: str | None = None, *,
                       max_vertices: int = MAX_VERTICES) -> World:
    """A World from a GeoJSON FeatureCollection (a parsed dict, or a path to a file)."""
    if not isinstance(obj, dict):
        path = Path(obj)
        name = name or path.stem
        obj = inputs.read_json(path, what="world", max_bytes=MAX_FILE_BYTES)
    name = name or "world"
    if not isinstance(obj, dict) or obj.get("type") != "FeatureCollection":
        raise SightlinkError(f"{name}: not a GeoJSON FeatureCollection")
    features = obj.get("features")
    if not isinstance(features, list):
        raise SightlinkError(f"{name}: FeatureCollection has no 'features' list")
    cprops = obj.get("properties")
    if cprops is not None and not isinstance(cprops, dict):
        raise SightlinkError(f"{name}: the collection's 'properties' must be an object")
    boundary = None
    obstacles, props, labels = [], [], []
    vertices = 0
    for i, feat in enumerate(features):
        label = _feature_label(feat, i)
        if not isinstance(feat, dict) or feat.get("type") != "Feature":
            raise SightlinkError(f"{name}: {label} is not a GeoJSON Feature")
        fprops = feat.get("properties")
        if fprops is None:
            fprops = {}
        if not isinstance(fprops, dict):
            raise SightlinkError(f"{name}: {label}: 'properties' must be an object")
        role = fprops.get("role")
        if role not in ("boundary", "obstacle"):
            if role is None:
                raise SightlinkError(f"{name}: {label} has no 'role' (boundary or obstacle)")
            continue  # annotations (operator, units, ...) travel along unharmed
        geom, n = _geometry(feat.get("geometry"), f"{name}: {label}")
        vertices += n
        if vertices > max_vertices:
            raise TooLarge("world vertices", vertices, max_vertices, parameter="max_vertices",
                           hint="simplify the world")
        if role == "boundary":
            if boundary is not None:
                raise SightlinkError(f"{name}: {label} is a second boundary; a world has exactly one")
            if not isinstance(geom, Polygon):
                raise SightlinkError(f"{name}: {label}: the boundary must be one Polygon")
            boundary = geom
        else:
            if not isinstance(geom, (Polygon, MultiPolygon)):
                raise SightlinkError(f"{name}: {label}: an obstacle must be a Polygon or MultiPolygon")
            extra = {k: v for k, v in fprops.items() if k != "role"}
            obstacles.append(geom)
            props.append(extra)
            labels.append(f"{name}: {label}")
    if boundary is None:
        raise SightlinkError(f"{name}: no feature with role 'boundary'")
    origin = _origin((cprops or {}).get("origin"), name)
    return World.from_polygons(boundary, obstacles, props, origin=origin, name=name, labels=labels)


def _feature_label(feat: Any, i: int) -> str:
    if isinstance(feat, dict):
        props = feat.get("properties")
        for key in ("name", "id"):
            if isinstance(props, dict) and isinstance(props.get(key), (str, int)):
                return f"feature {i} ({str(props[key])[:40]})"
        if isinstance(feat.get("id"), (str, int)):
            return f"feature {i} ({str(feat['id'])[:40]})"
    return f"feature {i}"


def _geometry(geom: Any, label: str):
    """The shapely geometry of a GeoJSON Polygon/MultiPolygon, and its vertex count."""
    if not isinstance(geom, dict) or "type" not in geom:
        raise SightlinkError(f"{label} has no geometry")
    coords = geom.get("coordinates")
    if geom["type"] == "Polygon":
        polys = [coords]
    elif geom["type"] == "MultiPolygon":
        if not isinstance(coords, list) or not coords:
            raise SightlinkError(f"{label}: a MultiPolygon needs a list of polygons")
        polys = coords
    else:
        raise SightlinkError(f"{label}: geometry type {str(geom['type'])[:40]!r} is not a Polygon or MultiPolygon")
    n = 0
    for poly in polys:
        if not isinstance(poly, list) or not poly:
            raise SightlinkError(f"{label}: a polygon must be a non-empty list of rings")
        for ring in poly:
            if not isinstance(ring, list) or len(ring) < 4:
                raise SightlinkError(f"{label}: a ring must be a list of at least 4 positions")
            for pos in ring:
                _position(pos, label)
            if ring[0][:2] != ring[-1][:2]:
                raise SightlinkError(f"{label}: a ring is not closed (first and last positions differ)")
            n += len(ring) - 1
    try:
        return shape({"type": geom["type"], "coordinates": coords}), n
    except Exception as exc:  # shapely reports malformed coordinates in several ways
        raise SightlinkError(f"{label}: malformed geometry ({inputs._short(exc)})") from None


def _position(pos: Any, label: str) -> None:
    """A position is [x, y] or [x, y, z] of finite numbers within ±MAX_COORD metres."""
    ok = isinstance(pos, list) and 2 <= len(pos) <= 3 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in pos)
    # ints are at most 300 digits (planning.inputs), so float() cannot overflow here
    if not ok or not all(math.isfinite(float(v)) and abs(float(v)) <= MAX_COORD for v in pos):
        shown = inputs._short(repr(pos))[:60]
        raise SightlinkError(f"{label}: bad position {shown} (needs finite x, y within ±{MAX_COORD:g} m)")


def _origin(value: Any, name: str) -> Origin | None:
    if value is None:
        return None
    try:
        if isinstance(value, dict):
            return Origin(*(inputs.finite(value[k], f"origin {k}") for k in ("lat", "lon")),
                          inputs.finite(value.get("alt", 0.0), "origin alt"))
        if isinstance(value, list) and len(value) in (2, 3):
            return Origin(*(inputs.finite(v, "origin") for v in value))
    except SightlinkError as exc:
        raise SightlinkError(f"{name}: {exc}") from None
    except KeyError:
        pass
    raise SightlinkError(f"{name}: origin must be {{'lat': .., 'lon': .., 'alt': ..}} or [lat, lon, alt]")


# ------------------------------------------------------------------ map_server
def world_from_map_server(yaml_path: str | os.PathLike, name: str | None = None, *,
                          max_cells: int = MAX_CELLS, max_vertices: int = MAX_VERTICES) -> World:
    """A World from a ROS map_server map (YAML + PGM/PNG occupancy grid).

    Cells whose occupancy probability exceeds ``occupied_thresh`` are obstacles, and so are
    unknown cells (between the thresholds, trinary mode): line of sight through unmapped
    space is not assumed. The boundary is the image's extent. Obstacle outlines follow the
    cell edges to within half a cell (OpenCV contours of the cell centres, grown by half a
    cell with mitred corners).
    """
    cv2 = need("cv2", "a ROS map_server map")

    path = Path(yaml_path)
    name = name or path.stem
    meta = inputs.read_yaml(path, what="map", max_bytes=1 << 20)
    where = f"map {path}"
    if not isinstance(meta, dict):
        raise SightlinkError(f"{where}: map YAML is not a mapping")
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise SightlinkError(f"{where}: map YAML lacks '{key}'")
    if not isinstance(meta["image"], str) or not meta["image"]:
        raise SightlinkError(f"{where}: image must be a file name")
    res = _field(inputs.finite, meta["resolution"], where, "resolution", 1e-6, 1e4)
    org = meta["origin"]
    if not (isinstance(org, list) and len(org) == 3):
        raise SightlinkError(f"{where}: origin must be [x, y, yaw]")
    ox, oy = (_field(inputs.finite, v, where, "origin", -MAX_COORD, MAX_COORD) for v in org[:2])
    yaw = _field(inputs.finite, org[2], where, "origin yaw", -100.0, 100.0)
    negate = meta.get("negate", 0)
    if negate not in (0, 1) or not isinstance(negate, (int, bool)):
        raise SightlinkError(f"{where}: negate must be 0 or 1, got {inputs._short(repr(negate))[:40]}")
    occ_th = _field(inputs.finite, meta.get("occupied_thresh", 0.65), where, "occupied_thresh", 0.0, 1.0)
    free_th = _field(inputs.finite, meta.get("free_thresh", 0.196), where, "free_thresh", 0.0, 1.0)
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise SightlinkError(f"{where}: mode must be trinary, scale or raw, got {inputs._short(repr(mode))[:40]}")
    img_path = path.parent / meta["image"]
    data = inputs.read_bytes(img_path, what="map image", max_bytes=MAX_FILE_BYTES)
    w, h = _image_size(data, f"map image {img_path}")
    if w * h > max_cells:
        raise TooLarge("map image cells", w * h, max_cells, parameter="max_cells", hint="downsample the map")
    if w * h * res * res > 1e14 or not math.isfinite(w * res + abs(ox)):
        raise SightlinkError(f"{where}: the map's extent ({w} × {h} cells of {res:g} m) is absurdly large")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != (h, w):
        raise SightlinkError(f"{where}: cannot decode map image {img_path}")
    value = img.astype(np.float32) / 255.0
    occ = value if negate else 1.0 - value
    blocked = occ > occ_th
    if mode == "trinary":
        blocked |= ~(occ < free_th) & ~blocked  # unknown cells
    mask = blocked.astype(np.uint8)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if sum(len(c) for c in contours) > max_vertices:
        raise TooLarge("world vertices", sum(len(c) for c in contours), max_vertices, parameter="max_vertices",
                       hint="simplify the map")
    polys = []
    hier = hierarchy[0] if hierarchy is not None else []

    def to_world(c: np.ndarray) -> np.ndarray:
        c = c.reshape(-1, 2).astype(float)
        # cell (col, row) centre; image row 0 is the top (largest y)
        return np.column_stack([(c[:, 0] + 0.5) * res, (h - c[:, 1] - 0.5) * res])

    grow = dict(distance=res / 2, join_style="mitre", cap_style="square")
    for i, c in enumerate(contours):
        if hier[i][3] != -1:
            continue  # a hole; handled with its parent
        outer = _cells_outline(to_world(c), grow)
        child = hier[i][2]
        while child != -1:
            # a hole's contour runs over the blocked cells around it and cuts its corners;
            # trace the free cells it encloses instead, and grow them to their cell edges
            canvas = np.zeros_like(mask)
            cv2.drawContours(canvas, contours, child, 1, thickness=cv2.FILLED)
            canvas &= 1 - mask
            for free_c in cv2.findContours(canvas, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)[0]:
                outer = outer.difference(_cells_outline(to_world(free_c), grow))
            child = hier[child][0]
        polys.extend(polygons_of(outer))
    box = shapely.box(0, 0, w * res, h * res)
    obstacles = [p for p in (shapely.intersection(box, poly) for poly in polys) if not p.is_empty]
    obstacles = [g for p in obstacles for g in polygons_of(p) if g.area > 1e-12]

    def place(g):
        g = shapely.affinity.rotate(g, yaw, origin=(0, 0), use_radians=True)
        return shapely.affinity.translate(g, ox, oy)

    boundary = place(box)
    merged = shapely.union_all([place(o) for o in obstacles]) if obstacles else None
    merged_polys = polygons_of(merged) if merged is not None else []
    # obstacles covering the whole map leave no free space: that is a broken map
    if merged is not None and merged.area >= boundary.area * (1 - 1e-9):
        raise SightlinkError(f"{where}: the map has no free cells")
    return World.from_polygons(boundary, merged_polys, name=name)


def _field(check, value, where: str, name: str, lo: float, hi: float) -> float:
    try:
        return check(value, name, lo, hi)
    except SightlinkError as exc:
        raise SightlinkError(f"{where}: {exc}") from None


def _image_size(data: bytes, where: str) -> tuple[int, int]:
    """(width, height) from a PNG or PGM header, read before the image is decoded."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] in (b"P2", b"P5"):
        tokens: list[bytes] = []
        for line in data[2:4096].split(b"\n"):
            tokens.extend(line.split(b"#", 1)[0].split())
            if len(tokens) >= 2:
                break
        try:
            w, h = int(tokens[0]), int(tokens[1])
        except (IndexError, ValueError):
            raise SightlinkError(f"{where}: broken PGM header") from None
        if w <= 0 or h <= 0:
            raise SightlinkError(f"{where}: image has no cells")
        return w, h
    raise SightlinkError(f"{where}: not a PGM or PNG image")


def _cells_outline(centres: np.ndarray, grow: dict):
    """The region covered by the cells whose centres a contour runs through, and inside it."""
    line = shapely.LineString(centres) if len(centres) > 1 else shapely.Point(centres[0])
    region = line.buffer(**grow)
    if len(centres) >= 3:
        region = region.union(shapely.make_valid(Polygon(centres)).buffer(**grow))
    return region
