"""Regenerate the built-in worlds in planning/data/ (deterministic; run from the repo root)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry import Polygon, mapping

DATA = Path(__file__).resolve().parent.parent / "planning" / "data"


def collection(name, boundary, obstacles, origin):
    feats = [{"type": "Feature", "properties": {"role": "boundary", "name": "boundary"}, "geometry": mapping(boundary)}]
    for i, (poly, props) in enumerate(obstacles):
        feats.append({"type": "Feature", "properties": {"role": "obstacle", "name": f"{name}-{i}", **props},
                      "geometry": mapping(shapely.set_precision(poly, 0.01))})
    return {"type": "FeatureCollection", "properties": {"name": name, "origin": origin}, "features": feats}


def field():
    """A 100 m square field with one central polygonal obstacle."""
    ob = Polygon([(38, 30), (62, 34), (70, 52), (58, 68), (44, 64), (36, 50), (46, 46)])
    return collection("field", shapely.box(0, 0, 100, 100), [(ob, {"attenuation_db_per_m": 1.5})],
                      {"lat": 45.4215, "lon": -75.6972, "alt": 70.0})


def urban():
    """A 240 m x 180 m block of streets with 12 buildings of several shapes."""
    b = []
    rect = lambda x, y, w, h: shapely.box(x, y, x + w, y + h)
    b.append(rect(15, 15, 40, 30))
    b.append(rect(75, 15, 30, 45))
    b.append(Polygon([(125, 15), (175, 15), (175, 30), (145, 30), (145, 55), (125, 55)]))  # L-shape
    b.append(rect(195, 20, 30, 30))
    b.append(rect(15, 70, 25, 40))
    b.append(shapely.affinity.rotate(rect(60, 80, 35, 20), 25, origin="centroid"))
    b.append(rect(115, 75, 20, 20))
    b.append(Polygon([(155, 70), (200, 70), (200, 115), (185, 115), (185, 85), (155, 85)]))
    b.append(rect(15, 130, 45, 35))
    b.append(Polygon([(80, 125), (120, 125), (128, 145), (110, 165), (80, 160)]))
    b.append(rect(145, 130, 30, 35))
    b.append(rect(195, 135, 30, 30))
    props = [{"attenuation_db_per_m": 2.0 + 0.5 * (i % 3), "kind": "building"} for i in range(len(b))]
    return collection("urban", shapely.box(0, 0, 240, 180), list(zip(b, props)),
                      {"lat": 45.4200, "lon": -75.7000, "alt": 65.0})


def cluttered():
    """A 150 m square site strewn with small convex and non-convex obstacles (>= 200 vertices)."""
    rng = np.random.default_rng(20261213)
    placed: list[Polygon] = []
    while len(placed) < 48:
        cx, cy = rng.uniform(8, 142, size=2)
        n = int(rng.integers(4, 8))
        ang = np.sort(rng.uniform(0, 2 * math.pi, n))
        rad = rng.uniform(2.0, 6.0, n)
        if rng.random() < 0.3:
            rad[::2] *= 0.45  # a star-like, non-convex outline
        poly = Polygon(np.column_stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)]))
        if not poly.is_valid or poly.area < 4:
            continue
        if any(poly.distance(p) < 2.5 for p in placed):
            continue
        placed.append(poly)
    props = [{"attenuation_db_per_m": 1.0} for _ in placed]
    return collection("cluttered", shapely.box(0, 0, 150, 150), list(zip(placed, props)),
                      {"lat": 45.4180, "lon": -75.7030, "alt": 60.0})


if __name__ == "__main__":
    import shapely.affinity  # noqa: F401

    DATA.mkdir(parents=True, exist_ok=True)
    for make in (field, urban, cluttered):
        fc = make()
        (DATA / f"{fc['properties']['name']}.geojson").write_text(json.dumps(fc, indent=1) + "\n")
        n = sum(len(f["geometry"]["coordinates"][0]) - 1 for f in fc["features"][1:])
        print(fc["properties"]["name"], len(fc["features"]) - 1, "obstacles", n, "obstacle vertices")
