"""A table like the dissertation's Table 5.1: two Dubins vehicles, two units (case study 2).

For each method (multi-objective RRT*, weighted sum, Tchebycheff, plain RRT*) and each
vehicle, the mean +- standard deviation over seeds of the path length and the visibility
cost (mean over both units of the fraction of the path from which the unit is not in LoS
within the sight range; lower is better) after 500, 2,000 and 5,000 iterations. Every seed
grows one tree per vehicle and method, and reads the (shortcut) solution at each
checkpoint; for the multi-objective method that is the default path of ``plan-path``, the
utopia-closest member of the tree's Pareto front of paths.

    python benchmarks/table51.py [--quick] [--seeds N] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from planning.motion.casestudies import CASE2
from planning.motion.multiobjective import make_objective, planned_paths, report_path
from planning.motion.rrtstar import RRTStar
from planning.motion.statespace import make_space
from planning.motion.validity import ValidityChecker
from planning.loaders import load_world

METHODS = ("multi", "weighted", "tchebycheff", "rrtstar")
UNITS = CASE2.vehicles[0].units
SIGHT = CASE2.sight_range
VEHICLES = tuple((v.start, v.goal) for v in CASE2.vehicles)
TURNING = CASE2.turning_radius


def run(world, method, vehicle, seed, checkpoints):
    start, goal = VEHICLES[vehicle]
    space = make_space("dubins", TURNING)
    val = ValidityChecker(world, space, 0.0)
    scale = float(np.hypot(*(goal.representative() - start[:2])))
    obj = make_objective(world, method, UNITS, SIGHT, length_scale=scale)
    p = RRTStar(space, val, obj, start, goal, np.random.default_rng(seed), step=6.0)
    out = []
    for k in checkpoints:
        p.solve(iterations=k - p.iterations)
        rep = report_path(world, space, planned_paths(p)[0], UNITS, SIGHT)
        out.append((rep.length, rep.visibility_cost) if rep.found else (np.nan, np.nan))
    return out


def main(quick: bool = False, seeds: int | None = None, json_path: str | None = None,
         checkpoints: tuple[int, ...] | None = None) -> dict:
    world = load_world("field")
    checkpoints = checkpoints or ((100, 300, 500) if quick else (500, 2000, 5000))
    n_seeds = seeds or (3 if quick else 20)
    results = {}
    t0 = time.perf_counter()
    for method in METHODS:
        for v in range(len(VEHICLES)):
            runs = np.array([run(world, method, v, seed, checkpoints) for seed in range(n_seeds)])  # (S, C, 2)
            results[(method, v)] = runs
            print(f"  {method} A{v + 1}: {n_seeds} seeds done at {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    elapsed = time.perf_counter() - t0
    print(f"Table 5.1-like: field world, 2 Dubins vehicles (r = {TURNING} m), units {UNITS.tolist()}, "
          f"sight range {SIGHT} m, {n_seeds} seeds per method ({elapsed:.0f} s)")
    print("mean ± sd; visibility cost = fraction of the path with a unit not in LoS (mean over units)")
    head = f"{'vehicle':8s}{'iter':>6s}  {'objective':11s}" + "".join(f"{m:>20s}" for m in METHODS)
    print(head)
    table = {}
    for v in range(len(VEHICLES)):
        for c, k in enumerate(checkpoints):
            for o, name in ((1, "visibility"), (0, "length")):
                cells = ""
                for m in METHODS:
                    vals = results[(m, v)][:, c, o]
                    found = np.isfinite(vals)
                    mu, sd = (np.mean(vals[found]), np.std(vals[found])) if found.any() else (np.nan, np.nan)
                    fmt = f"{mu:.3f} ± {sd:.3f}" if o == 1 else f"{mu:.1f} ± {sd:.1f}"
                    if found.sum() < len(vals):
                        fmt += f" ({found.sum()}/{len(vals)})"
                    cells += f"{fmt:>20s}"
                    table[f"vehicle{v + 1}/{k}/{name}/{m}"] = {"mean": mu, "sd": sd, "found": int(found.sum())}
                print(f"{'A' + str(v + 1):8s}{k:6d}  {name:11s}{cells}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(table, f, indent=1)
    return table


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 seeds at 100/300/500 iterations")
    ap.add_argument("--seeds", type=int, help="seeds per method (default 20)")
    ap.add_argument("--json", help="also write the table as JSON")
    ap.add_argument("--checkpoints", help="comma-separated iteration counts (default 500,2000,5000)")
    a = ap.parse_args()
    main(a.quick, a.seeds, a.json, tuple(int(k) for k in a.checkpoints.split(",")) if a.checkpoints else None)
    sys.exit(0)
