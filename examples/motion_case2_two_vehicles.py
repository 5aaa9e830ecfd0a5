"""Case study 2 of §5.11: two Dubins vehicles, two units; multi-objective vs the scalarisations.

Each vehicle keeps both units in sight (visibility cost = mean over the units) while
driving to its goal; the multi-objective RRT*, the weighted sum and Tchebycheff runs share
the tree code and seeds (as in Figure 5.3). Writes motion_case2.png. The numbers over
many seeds are benchmarks/table51.py.

    python examples/motion_case2_two_vehicles.py [OUT_DIR] [--quick]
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
from planning.motion.casestudies import CASE2  # noqa: E402
from planning.loaders import load_world  # noqa: E402

UNITS, SIGHT, TURNING = CASE2.vehicles[0].units, CASE2.sight_range, CASE2.turning_radius
VEHICLES = tuple((v.start, v.goal) for v in CASE2.vehicles)


def main(out_dir: str = ".", quick: bool = False) -> dict:
    world = load_world("field")
    space = make_space("dubins", TURNING)
    iterations = 400 if quick else 2000
    methods = ("multi", "weighted", "tchebycheff")
    fig, axes = plt.subplots(1, 3, figsize=(16, 6))
    out = {}
    for ax, method in zip(axes, methods):
        plot.draw_world(ax, world)
        lines = []
        for v, ((start, goal), colour) in enumerate(zip(VEHICLES, ("#2ca02c", "#d62728"))):
            scale = float(np.hypot(*(goal.representative() - start[:2])))
            obj = make_objective(world, method, UNITS, SIGHT, length_scale=scale)
            p = RRTStar(space, ValidityChecker(world, space, 0.0), obj, start, goal, np.random.default_rng(v))
            p.solve(iterations=iterations)
            sol = planned_paths(p)[0]
            rep = report_path(world, space, sol, UNITS, SIGHT)
            out[(method, v)] = rep
            draw_tree(ax, p, colour="#b5dcb5" if v == 0 else "#f3b6b6", max_edges=2500)
            draw_goal(ax, goal)
            draw_start(ax, start, label=None)
            if sol.found:
                draw_path(ax, sol.poses, colour, label=f"A{v + 1}")
                lines.append(f"A{v + 1}: {rep.length:.0f} m, vis {rep.visibility_cost:.2f}")
            print(f"{method:12s} A{v + 1}: length {rep.length:6.1f} m  visibility cost {rep.visibility_cost:.3f}")
        draw_units(ax, UNITS, SIGHT)
        ax.set_title(f"{method}, {iterations} iterations\n" + "; ".join(lines))
    fig.tight_layout()
    print(f"picture written to {plot.save(fig, os.path.join(out_dir, 'motion_case2.png'))}")
    return out


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--quick"]
    main(args[0] if args else ".", "--quick" in sys.argv)
