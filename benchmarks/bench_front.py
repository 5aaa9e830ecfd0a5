"""Pareto front of the multi-objective RRT* against a sweep of weighted-sum runs, at equal wall time.

For each layout and seed: one ``multi`` run (Dubins, r = 3 m) whose whole call, tree and
front extraction, takes T seconds of wall time; a sweep of 8 ``weighted`` runs with
length weights 0.05 ... 0.95 (the rest on visibility) that share the same T between them;
and one ``weighted`` run with the default weights for the whole T. Objectives: path length
(m) and visibility cost (mean over the units of the fraction of the path from which the
unit is not in LoS within the sight range). The front of the sweep is the non-dominated
set of its 8 paths.

Hypervolume: the area dominated by a front and bounded by the reference point
(3 x the start-goal distance in metres, visibility cost 1.05, so a path that never sees the unit still counts); larger is better. The table
gives medians over seeds, the ratio multi / sweep of the medians, how often the multi
front's hypervolume is >= the sweep's, and how often the default multi path is not
dominated by the default weighted path.

    python benchmarks/bench_front.py [--quick] [--seeds N] [--time T] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from planning.motion.casestudies import CASE1, CASE2
from planning.motion.multiobjective import plan_path
from planning.motion.rrtstar import GoalRegion
from planning.loaders import load_world
from planning.world import World

SWEEP = np.linspace(0.05, 0.95, 8)


def corridor() -> World:
    import shapely

    return World.from_polygons(shapely.box(0, 0, 100, 45), [shapely.box(20, 8, 80, 35)], name="corridor")


#: name -> (world, start, goal, units, sight range)
LAYOUTS = {
    "table5.1 A1": (lambda: load_world("field"), CASE2.vehicles[0].start, CASE2.vehicles[0].goal,
                    CASE2.vehicles[0].units, CASE2.sight_range),
    "case 1": (lambda: load_world("field"), CASE1.vehicles[0].start, CASE1.vehicles[0].goal,
               CASE1.vehicles[0].units, CASE1.sight_range),
    "corridor": (corridor, np.array([5.0, 4.0, 0.0]), GoalRegion.point(95.0, 4.0, 3.0), np.array([[50.0, 42.0]]), 25.0),
}


def hypervolume(points: np.ndarray, ref: np.ndarray) -> float:
    """Area dominated by 2-D points (minimisation) inside the box below ``ref``."""
    p = np.asarray(points, float).reshape(-1, 2)
    p = p[(p < ref).all(axis=1)]
    if not len(p):
        return 0.0
    p = p[np.lexsort((p[:, 1], p[:, 0]))]
    area, best_y = 0.0, ref[1]
    for i, (x, y) in enumerate(p):
        if y < best_y:
            nxt = ref[0]
            area += (nxt - x) * (best_y - y)
            best_y = y
    return area


def _hv_check() -> None:
    # two boxes: (1, 2) -> (3, 3) area 2, (2, 1) -> (3, 3) area 2, overlap 1
    assert abs(hypervolume(np.array([[1, 2], [2, 1]]), np.array([3.0, 3.0])) - 3.0) < 1e-12


def _point(rep) -> tuple[float, float]:
    return (rep.length, rep.visibility_cost) if rep.found else (math.inf, math.inf)


def dominates(a, b) -> bool:
    return all(x <= y for x, y in zip(a, b)) and any(x < y for x, y in zip(a, b))


def one_seed(layout, seed: int, budget: float) -> dict:
    make_world, start, goal, units, sight = layout
    world = make_world()
    common = dict(vehicle="dubins", turning_radius=3.0, units=units, sight_range=sight, seed=seed, step=6.0)

    # multi: the whole call within the budget; the tree stops early enough for the front
    t0 = time.perf_counter()
    reserve = [0.2 * budget]

    def stop_multi(_i):
        return time.perf_counter() - t0 >= budget - reserve[0]

    res = plan_path(world, start, goal, method="multi", front=True, stop=stop_multi, **common)
    multi_wall = time.perf_counter() - t0
    front = np.array([_point(r) for _, r in res.front]) if res.front else np.array([_point(res.report)])

    # the sweep shares the multi run's wall time; each run keeps back what the last one's shortcut took
    t1 = time.perf_counter()
    sweep, spare = [], 0.05 * budget
    units = np.asarray(units, float).reshape(-1, 2)
    for i, lam in enumerate(SWEEP):
        left = multi_wall - (time.perf_counter() - t1)
        share = left / (len(SWEEP) - i)
        ts = time.perf_counter()
        solve_until = ts + max(share - spare, 0.0)
        weights = [lam] + [(1 - lam) / len(units)] * len(units)
        r = plan_path(world, start, goal, method="weighted", weights=weights,
                      stop=lambda _i, t=solve_until: time.perf_counter() >= t, **common)
        spare = max(time.perf_counter() - solve_until, 0.0)
        sweep.append(_point(r.report))
    sweep_wall = time.perf_counter() - t1

    # the default weighted path, at the multi run's wall time
    t2 = time.perf_counter()
    w = plan_path(world, start, goal, method="weighted", stop=lambda _i: time.perf_counter() - t2 >= multi_wall * 0.9, **common)
    return {"front": front.tolist(), "sweep": sweep, "multi_default": _point(res.report),
            "weighted_default": _point(w.report), "multi_wall": multi_wall, "sweep_wall": sweep_wall,
            "weighted_wall": time.perf_counter() - t2, "multi_iterations": res.planner.iterations}


def main(quick: bool = False, seeds: int | None = None, budget: float | None = None,
         json_path: str | None = None) -> dict:
    _hv_check()
    n_seeds = seeds or (2 if quick else 20)
    budget = budget or (2.0 if quick else 6.0)
    out = {}
    t_start = time.perf_counter()
    print(f"multi front vs weighted sweep ({len(SWEEP)} weights) at equal wall time: T = {budget:g} s per "
          f"seed and side, {n_seeds} seeds, Dubins r = 3 m; HV reference point = (3 x start-goal distance, 1.05)")
    print(f"{'layout':14s}{'HV multi':>10s}{'HV sweep':>10s}{'multi/sweep':>12s}{'HV m>=s':>9s}"
          f"{'default ok':>11s}{'front size':>11s}{'walls m/s (s)':>15s}")
    for name, layout in LAYOUTS.items():
        _, start, goal, _, _ = layout
        d = float(np.hypot(*(goal.representative() - start[:2])))
        ref = np.array([3 * d, 1.05])
        rows = [one_seed(layout, s, budget) for s in range(n_seeds)]
        hv_m = np.array([hypervolume(np.array(r["front"]), ref) for r in rows])
        hv_s = np.array([hypervolume(np.array(r["sweep"]), ref) for r in rows])
        ok = np.array([not dominates(r["weighted_default"], r["multi_default"]) for r in rows])
        size = np.median([len(r["front"]) for r in rows])
        walls = (np.median([r["multi_wall"] for r in rows]), np.median([r["sweep_wall"] for r in rows]))
        ratio = np.median(hv_m) / np.median(hv_s) if np.median(hv_s) > 0 else math.inf
        print(f"{name:14s}{np.median(hv_m):10.2f}{np.median(hv_s):10.2f}{ratio:12.3f}"
              f"{(hv_m >= hv_s).mean():9.0%}{ok.mean():11.0%}{size:11.0f}{walls[0]:8.2f}/{walls[1]:.2f}", flush=True)
        out[name] = {"reference_point": ref.tolist(), "hv_multi": hv_m.tolist(), "hv_sweep": hv_s.tolist(),
                     "default_not_dominated": ok.tolist(), "runs": rows}
    print(f"({time.perf_counter() - t_start:.0f} s)")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, T = 2 s")
    ap.add_argument("--seeds", type=int, help="seeds per layout (default 20)")
    ap.add_argument("--time", type=float, help="wall time per seed and side, seconds (default 6)")
    ap.add_argument("--json", help="also write every run as JSON")
    a = ap.parse_args()
    main(a.quick, a.seeds, a.time, a.json)
    sys.exit(0)
