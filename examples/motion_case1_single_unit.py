"""Case study 1 of §5.11: one Dubins vehicle serving one unit beside a central obstacle.

Plain RRT* (length only) against the multi-objective RRT* after 500 and 3,000 iterations,
as in the dissertation's Figure 5.2; writes motion_case1.png with the four panels.

    python examples/motion_case1_single_unit.py [OUT_DIR] [--quick]
"""

from __future__ import annotations

import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from groundstation import plot  # noqa: E402
from groundstation.plot_motion import draw_goal, draw_path, draw_start, draw_tree, draw_units  # noqa: E402
from planning.motion import RRTStar, ValidityChecker, make_objective, make_space, report_path, planned_paths  # noqa: E402
from planning.motion.casestudies import CASE1  # noqa: E402
from planning.loaders import load_world  # noqa: E402

START, GOAL, UNIT = CASE1.vehicles[0].start, CASE1.vehicles[0].goal, CASE1.vehicles[0].units
SIGHT = CASE1.sight_range


def main(out_dir: str = ".", quick: bool = False) -> dict:
    world = load_world("field")
    space = make_space("dubins", 3.0)
    checkpoints = (150, 400) if quick else (500, 3000)
    fig, axes = plt.subplots(2, 2, figsize=(11, 11))
    numbers = {}
    for col, method in enumerate(("rrtstar", "multi")):
        obj = make_objective(world, method, UNIT, SIGHT, length_scale=80.0)
        p = RRTStar(space, ValidityChecker(world, space, 0.0), obj, START, GOAL, np.random.default_rng(1))
        for row, k in enumerate(checkpoints):
            p.solve(iterations=k - p.iterations)
            sol = planned_paths(p)[0]
            rep = report_path(world, space, sol, UNIT, SIGHT)
            numbers[(method, k)] = rep
            ax = axes[row, col]
            plot.draw_world(ax, world)
            draw_tree(ax, p)
            draw_goal(ax, GOAL)
            draw_start(ax, START)
            draw_units(ax, UNIT, SIGHT)
            if sol.found:
                draw_path(ax, sol.poses)
            name = "RRT*" if method == "rrtstar" else "multi-objective RRT*"
            ax.set_title(f"{name}, {k} iterations\nlength {rep.length:.1f} m, visibility cost {rep.visibility_cost:.2f}"
                         if rep.found else f"{name}, {k} iterations: no path")
            print(f"{name:22s} {k:5d} it: length {rep.length:7.1f} m  visibility cost {rep.visibility_cost:.3f}")
    fig.tight_layout()
    path = plot.save(fig, os.path.join(out_dir, "motion_case1.png"))
    print(f"picture written to {path}")
    return numbers


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--quick"]
    main(args[0] if args else ".", "--quick" in sys.argv)
