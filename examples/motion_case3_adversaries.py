"""Case study 3 of §5.11: one vehicle, two units, two adversaries (Algorithm 14).

The adversaries grow their own trees inside their reach d_e; vehicle nodes that an
adversary node sees within its firing range r_vis are removed, so the vehicle's tree
(green) keeps away while serving the units (as in Figure 5.4). Writes motion_case3.png.

    python examples/motion_case3_adversaries.py [OUT_DIR] [--quick]
"""

from __future__ import annotations

import os
import sys

import numpy as np

from groundstation.plot_motion import plot_plan
from planning.motion import Adversary, GoalRegion, RRTStar, ValidityChecker, make_objective, make_space
from planning.motion import plan_adversarial, report_path
from planning.world import load_world

START = np.array([50.0, 4.0, np.pi / 2])
GOAL = GoalRegion.point(50.0, 95.0, 4.0)
UNITS = np.array([[15.0, 50.0], [85.0, 70.0]])
ADVERSARIES = [Adversary(20.0, 20.0, 5.0, 12.0), Adversary(85.0, 45.0, 5.0, 12.0)]
SIGHT = 40.0


def main(out_dir: str = ".", quick: bool = False) -> dict:
    world = load_world("field")
    space = make_space("dubins", 3.0)
    iterations = 400 if quick else 2500
    obj = make_objective(world, "multi", UNITS, SIGHT, ADVERSARIES, length_scale=90.0)
    rng = np.random.default_rng(3)
    p = RRTStar(space, ValidityChecker(world, space, 0.0), obj, START, GOAL, rng)
    enemies = plan_adversarial(p, ADVERSARIES, rng, iterations=iterations)
    sol = p.solution()
    rep = report_path(world, space, sol, UNITS, SIGHT, ADVERSARIES)
    print(f"Algorithm 14, {iterations} iterations: found {rep.found}, length {rep.length:.1f} m, "
          f"visibility cost {rep.visibility_cost}, exposure {rep.exposure} m, "
          f"{int(p.alive[:p.n].sum())} of {p.n} vehicle nodes alive")
    where = plot_plan(os.path.join(out_dir, "motion_case3.png"), world, [p], [sol], [GOAL], [START], UNITS, SIGHT,
                      ADVERSARIES, enemy_trees=enemies,
                      title=f"adversarial multi-objective RRT*: exposure {rep.exposure:.1f} m" if rep.found else None)
    print(f"picture written to {where}")
    return {"report": rep}


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--quick"]
    main(args[0] if args else ".", "--quick" in sys.argv)
