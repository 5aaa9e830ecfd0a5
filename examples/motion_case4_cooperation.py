"""Case study 4 of §5.11: two cooperating vehicles (Algorithm 15) against no cooperation.

A1 serves B1 and A2 serves B2; with cooperation, nodes of the two trees sampled in the same
iteration that see each other get a reward on their labels, the others a penalty, and the
change propagates down the child lists (as in Figure 5.5). The mutual visibility reported
is the fraction of time steps, at equal speed, at which the two vehicles see each other.
Writes motion_case4.png.

    python examples/motion_case4_cooperation.py [OUT_DIR] [--quick]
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
from planning.motion import RRTStar, ValidityChecker, make_objective, make_space, planned_paths  # noqa: E402
from planning.motion import plan_cooperative, report_path  # noqa: E402
from planning.motion.casestudies import CASE4  # noqa: E402
from planning.visibility import visible_pairs  # noqa: E402
from planning.loaders import load_world  # noqa: E402

VEHICLES = tuple((v.start, v.goal, v.units) for v in CASE4.vehicles)
SIGHT = CASE4.sight_range


def mutual_visibility(world, a: np.ndarray, b: np.ndarray, sight: float) -> float:
    """Fraction of equal time steps (equal speeds, the shorter path waits at its end) in LoS."""
    n = max(len(a), len(b))
    ia = np.minimum(np.arange(n), len(a) - 1)
    ib = np.minimum(np.arange(n), len(b) - 1)
    return float(visible_pairs(world, a[ia, :2], b[ib, :2], sight_range=sight).mean())


def main(out_dir: str = ".", quick: bool = False) -> dict:
    world = load_world("field")
    space = make_space("dubins", 3.0)
    iterations = 400 if quick else 2500
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.5))
    out = {}
    for ax, cooperate in zip(axes, (True, False)):
        planners = []
        for v, (start, goal, unit) in enumerate(VEHICLES):
            obj = make_objective(world, "multi", unit, SIGHT, length_scale=90.0)
            planners.append(RRTStar(space, ValidityChecker(world, space, 0.0), obj, start, goal,
                                    np.random.default_rng(10 + v)))
        if cooperate:
            plan_cooperative(planners[0], planners[1], iterations, sight_range=SIGHT)
        else:
            for p in planners:
                p.solve(iterations=iterations)
        sols = [planned_paths(p)[0] for p in planners]
        plot.draw_world(ax, world)
        text = []
        for v, (p, sol, (start, goal, unit), colour) in enumerate(zip(planners, sols, VEHICLES, ("#2ca02c", "#d62728"))):
            rep = report_path(world, space, sol, unit, SIGHT)
            draw_tree(ax, p, colour="#b5dcb5" if v == 0 else "#f3b6b6", max_edges=2500)
            draw_goal(ax, goal)
            draw_start(ax, start, label=None)
            draw_units(ax, unit, None)
            if sol.found:
                draw_path(ax, sol.poses, colour, label=f"A{v + 1}")
                text.append(f"A{v + 1} {rep.length:.0f} m vis {rep.visibility_cost:.2f}")
        mutual = mutual_visibility(world, sols[0].poses, sols[1].poses, SIGHT) if all(s.found for s in sols) else float("nan")
        out[cooperate] = mutual
        name = "cooperative (Alg. 15)" if cooperate else "no cooperation"
        print(f"{name:22s}: {'; '.join(text)}; mutual visibility {mutual:.2f}")
        ax.set_title(f"{name}, {iterations} iterations\n{'; '.join(text)}; mutual LoS {mutual:.2f}")
    fig.tight_layout()
    print(f"picture written to {plot.save(fig, os.path.join(out_dir, 'motion_case4.png'))}")
    return out


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--quick"]
    main(args[0] if args else ".", "--quick" in sys.argv)
