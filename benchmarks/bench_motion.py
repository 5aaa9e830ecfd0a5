"""RRT* on the urban world: iterations per second and best cost after 1 s and 5 s.

Reference: OMPL's RRTstar (PyPI ``ompl``, a benchmark-only extra) on the same world,
start, steering range and time budget, in the same process; a Python state validity
function (shapely) with a motion-checking resolution of 0.5 m. Both planners get the same
goal region: the goal disc with any heading (for OMPL a ``GoalSampleableRegion`` whose
distance is the distance to the disc and which samples it uniformly with any heading).
Both costs are compared with the true optimum for a point robot: the visibility-graph
shortest path. A Dubins run is reported beside OMPL's DubinsStateSpace.

Figures are medians over the seeds (repeats). Every ratio is reference / ours: the cost
ratio is OMPL's cost / ours (> 1: our path is shorter), the speed ratio is OMPL's time per
iteration / ours (> 1: our iterations are faster); optimum ratios are cost / optimum.

    python benchmarks/bench_motion.py [--quick]
"""

from __future__ import annotations

import math
import random
import sys
import time

import numpy as np
import shapely
from shapely.geometry import Point

from planning.motion.objectives import PathLength
from planning.motion.rrtstar import GoalRegion, RRTStar
from planning.motion.statespace import make_space
from planning.motion.validity import ValidityChecker
from planning.recovery import VisibilityGraphPlanner
from planning.loaders import load_world

START = (10.0, 10.0, 0.0)
GOAL = (230.0, 170.0)
TOL = 2.0
_SEEDED: list[int] = []


def ours(world, kind, budgets, seed, step):
    space = make_space(kind, 3.0)
    p = RRTStar(space, ValidityChecker(world, space, 0.0), PathLength(), np.array(START),
                GoalRegion.point(*GOAL, TOL), np.random.default_rng(seed), step=step)
    out = []
    t0 = time.perf_counter()
    for b in budgets:
        p.solve(stop=lambda _i, b=b: time.perf_counter() - t0 >= b)
        out.append((p.iterations, float(p.best_cost()[0])))
    t1 = time.perf_counter()
    sol = p.solution()
    return out, sol.length if sol.found else math.inf, time.perf_counter() - t1


def _disc_goal(ob, si, kind, rnd):
    """OMPL goal: the disc of radius TOL around GOAL, any heading (our GoalRegion.point)."""

    class Disc(ob.GoalSampleableRegion):
        def __init__(self):
            super().__init__(si)
            self.setThreshold(1e-9)

        def distanceGoal(self, s):
            x, y = (s[0], s[1]) if kind == "point" else (s.getX(), s.getY())
            return max(0.0, math.hypot(x - GOAL[0], y - GOAL[1]) - TOL)

        def sampleGoal(self, s):
            r, a = TOL * math.sqrt(rnd.random()), rnd.uniform(0, 2 * math.pi)
            x, y = GOAL[0] + r * math.cos(a), GOAL[1] + r * math.sin(a)
            if kind == "point":
                s[0], s[1] = x, y
            else:
                s.setX(x); s.setY(y); s.setYaw(rnd.uniform(-math.pi, math.pi))  # noqa: E702

        def maxSampleCount(self):
            return 1 << 30

    return Disc()


def run_ompl(world, kind, budgets, seed, step):
    from ompl import base as ob, geometric as og, util as ou

    ou.setLogLevel(ou.LOG_ERROR)
    if not _SEEDED:
        # OMPL takes one seed per process; later runs continue that random stream
        ou.RNG.setSeed(seed)
        _SEEDED.append(seed)
    x0, y0, x1, y1 = world.bounds
    if kind == "point":
        space = ob.RealVectorStateSpace(2)
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, x0); bounds.setHigh(0, x1); bounds.setLow(1, y0); bounds.setHigh(1, y1)  # noqa: E702
        space.setBounds(bounds)
    else:
        space = ob.DubinsStateSpace(3.0, False)
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, x0); bounds.setHigh(0, x1); bounds.setLow(1, y0); bounds.setHigh(1, y1)  # noqa: E702
        space.setBounds(bounds)
    free = world.free_space
    shapely.prepare(free)

    def xy(s):
        return (s[0], s[1]) if kind == "point" else (s.getX(), s.getY())

    def valid(s):
        x, y = xy(s)
        return bool(shapely.intersects_xy(free, x, y))

    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(0.5 / space.getMaximumExtent())
    start = space.allocState()
    if kind == "point":
        start[0], start[1] = START[:2]
    else:
        start.setX(START[0]); start.setY(START[1]); start.setYaw(START[2])  # noqa: E702
    ss.setStartState(start)
    goal = _disc_goal(ob, si, kind, random.Random(seed))
    ss.setGoal(goal)
    ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    planner = og.RRTstar(si)
    planner.setRange(step)
    ss.setPlanner(planner)
    ss.setup()
    out = []
    spent = 0.0
    for b in budgets:
        ss.solve(b - spent)
        spent = b
        pdef = ss.getProblemDefinition()
        cost = pdef.getSolutionPath().length() if pdef.hasExactSolution() else math.inf
        out.append((planner.numIterations(), cost))
    return out


def main(quick: bool = False) -> dict:
    world = load_world("urban")
    x0, y0, x1, y1 = world.bounds
    step = math.hypot(x1 - x0, y1 - y0) / 20
    budgets = (0.5, 1.0) if quick else (1.0, 5.0)
    seeds = (0,) if quick else (0, 1, 2)
    # the exact optimum to the goal disc: shortest path through the visibility graph
    opt = VisibilityGraphPlanner(world)(np.array(START[:2]), Point(GOAL).buffer(TOL, quad_segs=256)).cost
    print(f"urban world, start {START[:2]} -> goal disc {GOAL} (radius {TOL} m, any heading, for both), "
          f"steering range {step:.1f} m; ratios are reference (OMPL) / ours")
    print(f"visibility-graph optimum (point robot): {opt:.2f} m")
    try:
        import ompl  # noqa: F401

        have_ompl = True
    except ImportError:
        have_ompl = False
        print("OMPL is not installed (pip install ompl): reference runs skipped")
    figures = {}
    for kind in ("point", "dubins"):
        rows = {"ours": [], "ompl": []}
        shortcut = []
        for seed in seeds:
            o, sc, _ = ours(world, kind, budgets, seed, step)
            rows["ours"].append(o)
            shortcut.append(sc)
            if have_ompl:
                rows["ompl"].append(run_ompl(world, kind, budgets, seed, step))
        print(f"\n{kind} robot, {len(seeds)} seed(s), medians")
        print(f"{'':10s}" + "".join(f"{f'it/s @{b:g}s':>14s}{f'cost @{b:g}s':>14s}" for b in budgets))
        for name, rr in rows.items():
            if not rr:
                continue
            cells = ""
            for k, b in enumerate(budgets):
                its = float(np.median([r[k][0] for r in rr])) / b
                costs = np.array([r[k][1] for r in rr])
                found = np.isfinite(costs)
                # a run without a path counts as infinitely long: the median is finite
                # when most runs found one
                cost = float(np.median(costs))
                text = f"{cost:.2f}" if found.all() else f"{cost:.2f} ({found.sum()}/{len(costs)})"
                cells += f"{its:14.0f}{text:>14s}"
                figures[(kind, name, b)] = (its, cost)
            print(f"{name:10s}{cells}")
        print(f"ours after shortcutting at {budgets[-1]:g} s: {np.median(shortcut):.2f}")
        figures[(kind, "ours-shortcut", budgets[-1])] = (0, float(np.median(shortcut)))
        for b in budgets:
            c = figures[(kind, "ours", b)][1]
            line = f"  @{b:g}s: ours/optimum {c / opt:.3f}" if kind == "point" else f"  @{b:g}s:"
            if have_ompl:
                co, its_o = figures[(kind, "ompl", b)][1], figures[(kind, "ompl", b)][0]
                ratio = co / c if math.isfinite(c) and math.isfinite(co) else math.nan
                line += f"  cost OMPL/ours {ratio:.3f}  time per iteration OMPL/ours {figures[(kind, 'ours', b)][0] / its_o:.2f}"
                if kind == "point":
                    line += f"  OMPL/optimum {co / opt:.3f}"
            print(line)
    # plain string keys, so callers can serialise the figures
    return {f"{k}/{n}/{b:g}s": {"iterations_per_s": v[0], "cost": v[1]} for (k, n, b), v in figures.items()}


if __name__ == "__main__":
    main("--quick" in sys.argv)
