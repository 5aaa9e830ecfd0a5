"""Pictures of worlds and results (matplotlib, no display needed).

`figure(world)` opens an axes with the world drawn, in metres, equal aspect; callers add
their layers and `save(fig, path)`. Colours are shared so that every picture reads alike.
"""

from __future__ import annotations

import os
from typing import Iterable

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import PathPatch  # noqa: E402
from matplotlib.path import Path as MplPath  # noqa: E402

from planning.errors import SightlinkError  # noqa: E402
from planning.world import World  # noqa: E402

COLOURS = {
    "obstacle": "#5b5b5b",
    "boundary": "#202020",
    "free": "#fbfbf7",
    "operator": "#d62728",
    "unit": "#1f77b4",
    "vehicle": "#2ca02c",
    "relay": "#ff7f0e",
    "visible": "#9ecae1",
    "path": "#9467bd",
}


def polygon_patch(geom, **kw) -> PathPatch:
    """A matplotlib patch for a shapely (Multi)Polygon, holes included."""
    verts, codes = [], []
    polys = getattr(geom, "geoms", [geom])
    for poly in polys:
        if poly.is_empty:
            continue
        for ring in [poly.exterior, *poly.interiors]:
            xy = np.asarray(ring.coords)
            verts.append(xy)
            codes.append([MplPath.MOVETO] + [MplPath.LINETO] * (len(xy) - 2) + [MplPath.CLOSEPOLY])
    if not verts:
        return PathPatch(MplPath(np.zeros((1, 2))), **kw)
    return PathPatch(MplPath(np.concatenate(verts), np.concatenate(codes)), **kw)


def draw_world(ax, world: World) -> None:
    """Boundary, free space and obstacles, in metres with equal aspect."""
    ax.add_patch(polygon_patch(world.boundary, facecolor=COLOURS["free"], edgecolor=COLOURS["boundary"], lw=1.2, zorder=0))
    for ob in world.obstacles:
        ax.add_patch(polygon_patch(ob, facecolor=COLOURS["obstacle"], edgecolor="black", lw=0.6, zorder=3))
    x0, y0, x1, y1 = world.bounds
    pad = 0.03 * max(x1 - x0, y1 - y0)
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")


def figure(world: World, title: str | None = None, size: float = 7.0):
    """A figure with the world drawn; returns (fig, ax)."""
    x0, y0, x1, y1 = world.bounds
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    fig, ax = plt.subplots(figsize=(size, max(3.0, min(size * aspect, 2 * size)) + 0.6))
    draw_world(ax, world)
    ax.set_title(title or world.name)
    return fig, ax


def points(ax, xy: Iterable, role: str, label: str | None = None, annotate: bool = False, **kw) -> None:
    """Scatter points of one role (operator, unit, vehicle, relay), optionally numbered."""
    xy = np.asarray(list(xy), dtype=float).reshape(-1, 2)
    if not len(xy):
        return
    marker = {"operator": "*", "unit": "o", "vehicle": "^", "relay": "s"}.get(role, "o")
    size = 180 if role == "operator" else 60
    ax.scatter(xy[:, 0], xy[:, 1], s=size, marker=marker, c=COLOURS.get(role, "k"), edgecolors="black",
               linewidths=0.6, zorder=6, label=label or role, **kw)
    if annotate:
        for i, (x, y) in enumerate(xy):
            ax.annotate(str(i), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8, zorder=7)


def save(fig, path: str | os.PathLike) -> str:
    """Write the figure (format from the file name) and close it; returns the absolute path."""
    path = os.fspath(path)
    try:
        fig.savefig(path, dpi=130, bbox_inches="tight")
    except (OSError, ValueError) as exc:
        raise SightlinkError(f"cannot write picture {path}: {exc}") from None
    finally:
        plt.close(fig)
    return os.path.abspath(path)
