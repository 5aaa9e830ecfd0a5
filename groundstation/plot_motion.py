"""Pictures of motion plans: the tree, the path, units, adversaries and the goal region."""

from __future__ import annotations

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.patches import Circle

from groundstation import plot
from planning.motion.rrtstar import RRTStar


def draw_tree(ax, planner: RRTStar, colour: str = "#b0b0b0", max_edges: int = 6000) -> None:
    """The planner's live tree edges, drawn as the steering curves they are."""
    n = planner.n
    child = np.flatnonzero(planner.alive[:n] & (planner.parent[:n] >= 0))[:max_edges]
    if child.size == 0:
        return
    st = planner.space.steer(planner.states[planner.parent[child]], planner.states[child])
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


def plot_plan(path, world, planners, solutions, goals, starts, units=(), sight_range=None, adversaries=(),
              enemy_trees=(), title=None) -> str:
    """One picture of one or more vehicles' plans; returns the absolute file name."""
    fig, ax = plot.figure(world, title)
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
