"""Pictures of line-of-sight networks (chapter 3): checks, recovery moves, placements.

Modelled on the dissertation's figures: the relay graph G_A and unit edges G_B over the
world (Fig. 3.6), a disconnected unit's visibility polygon with the candidate vehicles'
regions, the chosen goal region and path (Fig. 3.7–3.9), the arrangement of visibility
polygons with face labels next to the selected regions, the placed vehicles and the patrol
tour (Fig. 3.5, 3.10, 3.11).
"""

from __future__ import annotations

import numpy as np

from groundstation.plot import COLOURS, figure, plt, points, polygon_patch, save
from planning.network import NetworkCheck
from planning.placement import Placement
from planning.recovery import Recovery
from planning.visibility import visibility_polygon
from planning.world import World

_REGION_COLOURS = plt.get_cmap("tab10").colors


def _edges(ax, a: np.ndarray, b: np.ndarray, adj: np.ndarray, **kw) -> None:
    for i, j in zip(*np.nonzero(adj)):
        if a is not b or i < j:
            ax.plot([a[i, 0], b[j, 0]], [a[i, 1], b[j, 1]], zorder=4, **kw)


def _network(ax, q: np.ndarray, r: np.ndarray, check: NetworkCheck) -> None:
    _edges(ax, q, q, check.relay, color=COLOURS["vehicle"], lw=1.6)
    _edges(ax, q, r, check.coverage, color=COLOURS["unit"], lw=0.7, ls="--", alpha=0.7)
    points(ax, q, "vehicle", annotate=True)
    points(ax, r, "unit", annotate=True)
    d = list(check.disconnected_units)
    if d:
        ax.scatter(r[d, 0], r[d, 1], s=220, facecolors="none", edgecolors="red", lw=1.5,
                   zorder=7, label="disconnected")


def _lam(v: float | None) -> str:
    return "–" if v is None else f"{v:.3g}"


def plot_check(world: World, vehicles, units, check: NetworkCheck, path: str,
               sight_range: float | None = None) -> str:
    """G_A (solid) and G_B (dashed) edges, disconnected units ringed in red (cf. Fig. 3.6)."""
    q = np.asarray(vehicles, float).reshape(-1, 2)
    r = np.asarray(units, float).reshape(-1, 2)
    title = (f"{world.name}: {'valid' if check.valid else 'invalid'} — "
             f"λ₂(G_A) = {_lam(check.lambda2_relay)}, λ₂(G) = {_lam(check.lambda2_union)}")
    fig, ax = figure(world, title)
    _network(ax, q, r, check)
    ax.legend(loc="best", fontsize=7)
    return save(fig, path)


def plot_recovery(world: World, vehicles, units, res: Recovery, path: str,
                  sight_range: float | None = None) -> str:
    """Each move: the unit's visibility polygon, every candidate's region, goal and path."""
    q = np.asarray(vehicles, float).reshape(-1, 2)
    r = np.asarray(units, float).reshape(-1, 2)
    verdict = "recoverable" if res.recoverable else f"not recoverable ({len(res.remaining)} left)"
    fig, ax = figure(world, f"{world.name}: {len(res.moves)} move(s), {verdict}")
    for k, m in enumerate(res.moves):
        colour = _REGION_COLOURS[k % len(_REGION_COLOURS)]
        if m.unit is not None:
            ax.add_patch(polygon_patch(visibility_polygon(world, r[m.unit], sight_range=sight_range),
                                       facecolor=COLOURS["visible"], alpha=0.25, lw=0, zorder=1))
        for c in m.candidates:
            if not c.region.is_empty and c.vehicle != m.vehicle:
                ax.add_patch(polygon_patch(c.region, facecolor="none", edgecolor="grey",
                                           hatch="//", lw=0.5, alpha=0.6, zorder=2))
        ax.add_patch(polygon_patch(m.goal_region, facecolor=colour, alpha=0.45,
                                   edgecolor=colour, lw=1.2, zorder=2))
        ax.plot(m.path[:, 0], m.path[:, 1], color=colour, lw=2, zorder=5,
                label=f"vehicle {m.vehicle} → unit {m.unit} ({m.motion_cost:.1f} m)")
    _network(ax, q, r, res.initial)
    if res.moves:
        moved = sorted({m.vehicle for m in res.moves})
        ax.scatter(res.vehicles[moved, 0], res.vehicles[moved, 1], marker="^", s=70,
                   facecolors="white", edgecolors=COLOURS["vehicle"], lw=1.5, zorder=6,
                   label="after moving")
    ax.legend(loc="best", fontsize=7)
    return save(fig, path)


def plot_placement(world: World, units, pl: Placement, path: str) -> str:
    """Left: faces of the arrangement with labels (Fig. 3.10a); right: regions, vehicles,
    component polygons and the patrol tour (Fig. 3.5, 3.10b, 3.11)."""
    r = np.asarray(units, float).reshape(-1, 2)
    fig, ax = figure(world, f"{world.name}: {len(pl.faces)} faces")
    fig.set_size_inches(fig.get_size_inches()[0] * 2, fig.get_size_inches()[1])
    ax.set_position([0.05, 0.1, 0.42, 0.8])
    ax2 = fig.add_axes([0.54, 0.1, 0.42, 0.8])
    from groundstation.plot import draw_world
    draw_world(ax2, world)
    ax2.set_title(f"{len(pl.regions)} regions, case {pl.case}")
    cmap = plt.get_cmap("viridis")
    top = max((len(f.label) for f in pl.faces), default=1)
    for f in pl.faces:
        ax.add_patch(polygon_patch(f.polygon, facecolor=cmap(len(f.label) / top), alpha=0.5,
                                   edgecolor="white", lw=0.3, zorder=1))
        if f.polygon.area > 0.002 * world.free_space.area:
            c = f.polygon.representative_point()
            ax.annotate(",".join(map(str, f.label)), (c.x, c.y), fontsize=5, ha="center",
                        zorder=8)
    points(ax, r, "unit", annotate=True)
    if pl.patrol is not None:
        # the component graph G_A^CC (Fig. 3.5c): motion costs between the polygons
        anchors = [np.asarray(n.representative_point().coords[0]) for n in pl.patrol.nodes]
        for a in range(len(anchors)):
            for b in range(a + 1, len(anchors)):
                (xa, ya), (xb, yb) = anchors[a], anchors[b]
                ax2.plot([xa, xb], [ya, yb], color="grey", lw=0.6, ls="--", zorder=4)
                ax2.annotate(f"{pl.patrol.costs[a, b]:.0f}", ((xa + xb) / 2, (ya + yb) / 2),
                             fontsize=6, color="dimgrey", zorder=8)
        for node, (kind, _) in zip(pl.patrol.nodes, pl.patrol.node_kind):
            if kind == "component":
                ax2.add_patch(polygon_patch(node, facecolor=COLOURS["visible"], alpha=0.2,
                                            edgecolor=COLOURS["vehicle"], lw=0.6, ls=":",
                                            zorder=1))
    for k, g in enumerate(pl.regions):
        colour = _REGION_COLOURS[k % len(_REGION_COLOURS)]
        ax2.add_patch(polygon_patch(g.polygon, facecolor=colour, alpha=0.45, edgecolor=colour,
                                    lw=1.0, zorder=2))
        c = g.polygon.representative_point()
        ax2.annotate(f"P{k}: " + ",".join(map(str, g.covers)), (c.x, c.y), fontsize=6,
                     ha="center", zorder=8)
    points(ax2, r, "unit", annotate=True)
    static = np.array([a.goal for a in pl.assignments if not a.patrol]).reshape(-1, 2)
    points(ax2, static, "vehicle")
    rover = [a.goal for a in pl.assignments if a.patrol]
    points(ax2, rover, "relay", label="patrol vehicle")
    if pl.patrol is not None and pl.patrol.path is not None:
        p = pl.patrol.path
        ax2.plot(p[:, 0], p[:, 1], color=COLOURS["path"], lw=2, zorder=5,
                 label=f"patrol ({pl.patrol.cost:.1f} m)")
        ax2.legend(loc="best", fontsize=7)
    return save(fig, path)
