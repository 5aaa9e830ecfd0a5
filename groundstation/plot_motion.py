"""Pictures of motion plans: the tree, the path, units, adversaries and the goal region."""

from __future__ import annotations

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.patches import Circle

from groundstation import plot
from planning.motion.rrtstar import RRTStar


def draw_tree(ax, planner: RRTStar, colour: str = "#b0b0b0", max_edges: int = 6000) -> None:
    """The planner's live tree edges (of every label slot), drawn as the steering curves they are."""
    n = planner.n
    parent = planner.parent[:n]
    child, slot = np.nonzero(planner.alive[:n, None] & (parent >= 0))
    edges = np.unique(np.c_[parent[child, slot], child], axis=0)[:max_edges]
    if edges.size == 0:
        return
    st = planner.space.steer(planner.states[edges[:, 0]], planner.states[edges[:, 1]])
    poses, which = st.interpolate(1.0)
    same = which[1:] == which[:-1]
    segs = np.stack([poses[:-1, :2], poses[1:, :2]], axis=1)[same]
    ax.add_collection(LineCollection(segs, colors=colour, linewidths=0.4, zorder=1))


def draw_goal(ax, goal, colour: str = "#f2d024") -> None:
    if goal.polygon is not None:
        ax.add_patch(plot.polygon_patch(goal.polygon, facecolor=colour, alpha=0.6, edgecolor="#b89b00", zorder=2))
    else:
        ax.add_patch(Circle(goal.center, goal.tolerance, facecolor=colour, alpha=0.6, edgecolor="#b89b00", zorder=2))


def draw_path(ax, poses: np.ndarray, colour: str = "#d62728", label: str = "path") -> None:
    if len(poses):
        ax.plot(poses[:, 0], poses[:, 1], color=colour, lw=2.2, zorder=5, label=label)


def draw_start(ax, start: np.ndarray, colour: str = "#8e44ad", label: str = "start") -> None:
    ax.scatter([start[0]], [start[1]], marker="s", s=70, c=colour, edgecolors="black", zorder=7, label=label)
    ax.arrow(start[0], start[1], 3 * np.cos(start[2]), 3 * np.sin(start[2]), width=0.4, color=colour, zorder=7)


def draw_units(ax, units: np.ndarray, sight_range: float | None) -> None:
    units = np.asarray(units, float).reshape(-1, 2)
    if len(units):
        plot.points(ax, units, "unit", label="observed unit")
        if sight_range:
            for u in units:
                ax.add_patch(Circle(u, sight_range, fill=False, ls=":", ec=plot.COLOURS["unit"], zorder=2))


def draw_adversaries(ax, adversaries) -> None:
    for i, a in enumerate(adversaries):
        ax.scatter([a.x], [a.y], marker="X", s=90, c="#c0392b", edgecolors="black", zorder=7,
                   label="adversary" if i == 0 else None)
        ax.add_patch(Circle((a.x, a.y), a.reach, fill=False, ec="#c0392b", ls="--", zorder=2))
        ax.add_patch(Circle((a.x, a.y), a.reach + a.range, fill=False, ec="#c0392b", ls=":", lw=0.7, zorder=2))


def draw_front(fig, ax, front, chosen) -> None:
    """A Pareto front of paths: each path thin on the map, and the trade-off in a panel beside it.

    ``front`` is a sequence of (Solution, PathReport); ``chosen`` the index of the default path.
    The panel shows length against the visibility cost (or the exposure without units).
    """
    w, h = fig.get_size_inches()
    fig.set_size_inches(w + 0.75 * h, h)
    share = w / (w + 0.75 * h)
    ax.set_position([0.02, 0.08, share - 0.06, 0.84])
    side = fig.add_axes([share + 0.04, 0.18, 0.96 - share - 0.04, 0.64])
    colours = plot.plt.cm.viridis(np.linspace(0, 0.9, max(len(front), 1)))
    for i, (sol, _) in enumerate(front):
        if i != chosen:
            ax.plot(sol.poses[:, 0], sol.poses[:, 1], color=colours[i], lw=0.9, alpha=0.8, zorder=4)
    reports = [r for _, r in front]
    use_vis = reports and reports[0].visibility_cost is not None
    y = [r.visibility_cost if use_vis else (r.exposure or 0.0) for r in reports]
    x = [r.length for r in reports]
    side.plot(x, y, color="#888888", lw=0.8, zorder=1)
    side.scatter(x, y, c=colours[: len(x)], s=30, zorder=2, label="front")
    if 0 <= chosen < len(x):
        side.scatter([x[chosen]], [y[chosen]], marker="*", s=160, c="#d62728", edgecolors="black", zorder=3,
                     label="default path")
    side.set_xlabel("length (m)")
    side.set_ylabel("visibility cost" if use_vis else "exposure (m)")
    side.set_title(f"Pareto front: {len(x)} paths", fontsize=9)
    side.legend(fontsize=7)
    side.grid(alpha=0.3)


def plot_plan(path, world, planners, solutions, goals, starts, units=(), sight_range=None, adversaries=(),
              enemy_trees=(), title=None, front=(), chosen=-1) -> str:
    """One picture of one or more vehicles' plans; returns the absolute file name.

    ``front`` (sequence of (Solution, PathReport)) adds the first vehicle's Pareto front of
    paths, with ``chosen`` the index of its default path.
    """
    fig, ax = plot.figure(world, title)
    if front:
        draw_front(fig, ax, front, chosen)
    colours = ["#d62728", "#2ca02c", "#1f77b4", "#ff7f0e"]
    tree_colours = ["#c8c8c8", "#b5dcb5", "#b9cde6", "#f5d0a9"]
    for t in enemy_trees:
        draw_tree(ax, t, colour="#f1a9a0")
    for i, (pl, sol, goal, start) in enumerate(zip(planners, solutions, goals, starts)):
        if pl is not None:
            draw_tree(ax, pl, colour=tree_colours[i % 4])
        draw_goal(ax, goal)
        draw_start(ax, np.asarray(start, float), label="start" if i == 0 else None)
        if sol.found:
            draw_path(ax, sol.poses, colours[i % 4], label=f"vehicle {i + 1}" if len(planners) > 1 else "path")
    draw_units(ax, np.asarray(units, float).reshape(-1, 2), sight_range)
    draw_adversaries(ax, adversaries)
    ax.legend(loc="best", fontsize=7, framealpha=0.8)
    return plot.save(fig, path)
