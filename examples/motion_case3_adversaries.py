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
from planning.motion import RRTStar, ValidityChecker, make_objective, make_space, plan_adversarial, planned_paths, report_path
from planning.motion.casestudies import CASE3
from planning.loaders import load_world

START, GOAL, UNITS = CASE3.vehicles[0].start, CASE3.vehicles[0].goal, CASE3.vehicles[0].units
ADVERSARIES, SIGHT = list(CASE3.adversaries), CASE3.sight_range


def main(out_dir: str = ".", quick: bool = False) -> dict:
    world = load_world("field")
    space = make_space("dubins", 3.0)
    iterations = 400 if quick else 2500
    obj = make_objective(world, "multi", UNITS, SIGHT, ADVERSARIES, length_scale=90.0)
    rng = np.random.default_rng(3)
    p = RRTStar(space, ValidityChecker(world, space, 0.0), obj, START, GOAL, rng)
    enemies = plan_adversarial(p, ADVERSARIES, rng, iterations=iterations)
    sol = planned_paths(p)[0]
    rep = report_path(world, space, sol, UNITS, SIGHT, ADVERSARIES)
    vis = f"{rep.visibility_cost:.3f}" if rep.found else "-"
    exp = f"{rep.exposure:.1f}" if rep.found else "-"
    print(f"Algorithm 14, {iterations} iterations: found {rep.found}, length {rep.length:.1f} m, "
          f"visibility cost {vis}, exposure {exp} m, "
          f"{int(p.alive[:p.n].sum())} of {p.n} vehicle nodes alive")
    where = plot_plan(os.path.join(out_dir, "motion_case3.png"), world, [p], [sol], [GOAL], [START], UNITS, SIGHT,
                      ADVERSARIES, enemy_trees=enemies,
                      title=f"adversarial multi-objective RRT*: exposure {rep.exposure:.1f} m" if rep.found else None)
    print(f"picture written to {where}")
    return {"report": rep}


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--quick"]
    main(args[0] if args else ".", "--quick" in sys.argv)
