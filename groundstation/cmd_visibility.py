"""`sightlink-gs visibility`: the visibility polygon of one observer."""

from __future__ import annotations

import json
import time

import numpy as np

from groundstation.args import limit_flags, point, positive
from groundstation.args import world as load_world


def register(sub) -> None:
    p = sub.add_parser("visibility", help="exact visibility polygon of a point",
                       description="Compute the exact visibility polygon V(p) of an observer in a world.")
    p.add_argument("world", help="GeoJSON file, map_server YAML, or built-in name (field, urban, cluttered)")
    p.add_argument("--at", required=True, type=point, metavar="X,Y", help="observer position (m); --at=-3.5,2 for negatives")
    p.add_argument("--range", type=positive, metavar="R", help="maximum line-of-sight distance (m)")
    p.add_argument("--json", action="store_true", help="print a GeoJSON Feature")
    p.add_argument("--plot", metavar="FILE.png", help="draw world, observer and polygon")
    limit_flags(p)
    p.set_defaults(handler=run)


def run(args) -> int:
    from shapely.geometry import mapping

    from planning.visibility import visibility_polygon
    from planning.world import require_free

    world = load_world(args.world, args)
    at = require_free(world, [args.at], "observer")[0]
    t0 = time.perf_counter()
    poly = visibility_polygon(world, at, sight_range=args.range)
    elapsed = time.perf_counter() - t0
    share = poly.area / world.free_space.area
    if args.plot:
        from groundstation import plot

        fig, ax = plot.figure(world, f"{world.name}: visibility from ({at[0]:g}, {at[1]:g})")
        ax.add_patch(plot.polygon_patch(poly, facecolor=plot.COLOURS["visible"], edgecolor="#3182bd", alpha=0.7, lw=1, zorder=2))
        plot.points(ax, [at], "vehicle", label="observer")
        ax.legend(loc="upper right", fontsize=8)
        where = plot.save(fig, args.plot)
    if args.json:
        feature = {
            "type": "Feature",
            "geometry": mapping(poly),
            "properties": {
                "world": world.name,
                "observer": [float(at[0]), float(at[1])],
                "range": args.range,
                "area": poly.area,
                "free_area_share": share,
                "vertices": len(poly.exterior.coords) - 1 if not poly.is_empty else 0,
                "timing": {"polygon_s": elapsed},
            },
        }
        print(json.dumps(feature))
    else:
        print(f"visibility polygon of ({at[0]:g}, {at[1]:g}) in '{world.name}': area {poly.area:.1f} m² "
              f"({100 * share:.1f}% of free space), {len(np.asarray(poly.exterior.coords)) - 1} vertices")
    if args.plot and not args.json:
        print(f"picture written to {where}")
    return 0
