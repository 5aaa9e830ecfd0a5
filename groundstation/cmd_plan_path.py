"""`sightlink-gs plan-path`: a car-like (or point) vehicle's path by RRT* or multi-objective RRT*.

    sightlink-gs plan-path WORLD --start X,Y,YAW_DEG --goal X,Y[,RADIUS]
        [--observe X,Y ...] [--sight-range R] [--avoid X,Y,REACH,RANGE ...]
        [--vehicle dubins|reedsshepp|point] [--turning-radius R] [--radius R]
        [--method multi|rrtstar|weighted|tchebycheff] [--front]
        (--iterations K | --time S) [--max-iterations K]
        [--seed N] [--step M] [--json] [--plot FILE.png] [--qgc-plan FILE.plan|DIR] [--wp-radius M]

YAW_DEG is the ENU yaw in degrees: counter-clockwise from east (the x axis); the path's
poses carry the same (`path_fields` in the JSON names the columns).
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from groundstation.args import count, floats, nonnegative, plan_flags, positive
from planning.errors import BadParameter, SightlinkError, TooLarge
from planning.motion.multiobjective import MAX_ITERATIONS, METHODS, Adversary, plan_path
from planning.motion.rrtstar import GoalRegion
from planning.motion.statespace import make_space
from planning.motion.validity import ValidityChecker
from planning.loaders import load_world
from planning.world import require_free


def register(sub) -> None:
    p = sub.add_parser(
        "plan-path", help="RRT* / multi-objective RRT* path for a Dubins, Reeds-Shepp or point vehicle",
        description="Plan a path a car can drive from a start pose to a goal region, optionally keeping "
                    "units in sight (--observe) and out of adversaries' reach (--avoid).")
    p.add_argument("world", help="GeoJSON file, map_server YAML, or built-in name (field, urban, cluttered)")
    p.add_argument("--start", required=True, type=floats(3, 3, "X,Y,YAW_DEG"), metavar="X,Y,YAW_DEG",
                   help="start pose: metres, yaw in degrees counter-clockwise from east (ENU)")
    p.add_argument("--goal", required=True, type=floats(2, 3, "X,Y[,RADIUS]"), metavar="X,Y[,RADIUS]",
                   help="goal region: a disc (default radius 2 m), any heading")
    p.add_argument("--observe", action="append", default=[], type=floats(2, 2, "X,Y"), metavar="X,Y",
                   help="a unit the vehicle should keep in sight (repeatable)")
    p.add_argument("--sight-range", type=positive, default=50.0, metavar="R",
                   help="LoS range for observing units (m, default 50)")
    p.add_argument("--avoid", action="append", default=[], type=floats(4, 4, "X,Y,REACH,RANGE"),
                   metavar="X,Y,REACH,RANGE", help="an adversary: position, how far it moves (d_e), firing range (r_vis)")
    p.add_argument("--vehicle", choices=("dubins", "reedsshepp", "point"), default="dubins")
    p.add_argument("--turning-radius", type=positive, default=3.0, metavar="R", help="minimum turning radius (m, default 3)")
    p.add_argument("--radius", type=nonnegative, default=0.0, metavar="R", help="vehicle radius: clearance kept from obstacles (m)")
    p.add_argument("--method", choices=METHODS, default="multi",
                   help="multi (Pareto, the dissertation's), rrtstar (length only), weighted, tchebycheff")
    p.add_argument("--front", action="store_true",
                   help="multi only: also return the Pareto front of paths (JSON key front; drawn by --plot)")
    budget = p.add_mutually_exclusive_group(required=True)
    budget.add_argument("--iterations", type=count(1), metavar="K", help="number of RRT* iterations")
    budget.add_argument("--time", type=positive, metavar="S", help="planning time budget in seconds")
    p.add_argument("--max-iterations", type=count(1), default=MAX_ITERATIONS, metavar="K",
                   help=f"refuse --iterations above K (default {MAX_ITERATIONS:,})")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--step", type=positive, metavar="M", help="longest extension per iteration (m)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="draw the tree and the path")
    plan_flags(p, what="the path", clearance=False)
    p.set_defaults(handler=run)


def run(args) -> int:
    world = load_world(args.world)
    space = make_space(args.vehicle, args.turning_radius)
    validity = ValidityChecker(world, space, args.radius)
    sx, sy, sh = args.start
    start = np.array([sx, sy, math.radians(sh)])
    require_free(world, [start[:2]], "start")
    if not validity.states_valid(start[None])[0]:
        raise SightlinkError(f"start ({sx:g}, {sy:g}) is closer than the vehicle radius {args.radius:g} m to an obstacle or the boundary")
    gx, gy = args.goal[:2]
    g_radius = args.goal[2] if len(args.goal) == 3 else 2.0
    x0, y0, x1, y1 = world.bounds
    size = math.hypot(x1 - x0, y1 - y0)
    if not 0 < g_radius <= size:
        raise SightlinkError(f"goal radius must be > 0 and at most the world's diagonal ({size:.4g} m), got {g_radius:g}")
    require_free(world, [(gx, gy)], "goal")
    if not validity.states_valid(np.array([[gx, gy, 0.0]]))[0]:
        raise SightlinkError(f"goal ({gx:g}, {gy:g}) is closer than the vehicle radius {args.radius:g} m to an obstacle or the boundary")
    goal = GoalRegion.point(gx, gy, g_radius)
    units = require_free(world, args.observe, "observed unit") if args.observe else np.zeros((0, 2))
    adversaries = []
    for i, (ax_, ay, reach, rng_) in enumerate(args.avoid):
        require_free(world, [(ax_, ay)], f"adversary {i}")
        if reach < 0 or rng_ <= 0:
            raise SightlinkError(f"adversary {i}: reach must be >= 0 and range > 0, got {reach:g}, {rng_:g}")
        adversaries.append(Adversary(ax_, ay, reach, rng_))

    if args.front and args.method != "multi":
        raise SightlinkError(f"--front needs --method multi, got --method {args.method}")
    stop = None
    t0 = time.perf_counter()
    if args.time is not None:
        deadline = t0 + args.time
        stop = lambda _i: time.perf_counter() >= deadline  # noqa: E731 - the CLI owns the clock
    try:
        res = plan_path(
            world, start, goal, vehicle=args.vehicle, turning_radius=args.turning_radius, radius=args.radius,
            method=args.method, units=units, sight_range=args.sight_range, adversaries=adversaries,
            iterations=args.iterations, stop=stop, seed=args.seed, step=args.step, front=args.front,
            max_iterations=args.max_iterations)
    except (BadParameter, TooLarge) as exc:
        raise SightlinkError(_in_flags(exc)) from None
    sol, report, planner = res.solution, res.report, res.planner
    elapsed = time.perf_counter() - t0
    chosen = next((i for i, (s, _) in enumerate(res.front) if s is sol), -1)

    if args.plot:
        from groundstation.plot_motion import plot_plan

        title = f"{world.name}: {args.method} ({args.vehicle}), {planner.iterations} iterations"
        where = plot_plan(args.plot, world, [planner], [sol], [goal], [start], units, args.sight_range, adversaries,
                          enemy_trees=planner.enemy_trees, title=title, front=res.front, chosen=chosen)
    plans = files = None
    if args.qgc_plan:
        if not sol.found:
            raise SightlinkError("no path to write: none was found within the budget")
        plans, files = _write_qgc(args.qgc_plan, world, sol.poses, args)

    out = {
        "found": sol.found,
        "path_fields": ["x_m", "y_m", "yaw_deg"],
        "path": _poses(sol),
        "length": report.length if sol.found else None,
        "visibility_cost": report.visibility_cost,
        "per_unit_visibility_cost": list(report.per_unit),
        "exposure": report.exposure,
        "iterations": planner.iterations,
        "nodes": planner.n,
        "time_s": elapsed,
        "method": args.method,
        "vehicle": args.vehicle,
        "max_curvature": sol.curvature if sol.found else None,
    }
    if plans is not None:
        from groundstation.qgc import plans_json

        out["qgc_plans"] = plans_json(plans, files)
    if args.front:
        out["front"] = [{"length": r.length, "visibility_cost": r.visibility_cost, "exposure": r.exposure,
                         "per_unit_visibility_cost": list(r.per_unit), "path": _poses(s)} for s, r in res.front]
        out["front_default"] = chosen if chosen >= 0 else None
    if args.json:
        print(json.dumps(out))
    elif sol.found:
        extra = ""
        if report.visibility_cost is not None:
            extra += f", visibility cost {report.visibility_cost:.3f}"
        if report.exposure is not None:
            extra += f", exposure {report.exposure:.1f} m"
        print(f"path found: length {report.length:.2f} m{extra}; {planner.iterations} iterations in {elapsed:.2f} s, "
              f"{len(out['path'])} poses")
        for i, (_, r) in enumerate(res.front):
            mark = "*" if i == chosen else " "
            vis = f", visibility cost {r.visibility_cost:.3f}" if r.visibility_cost is not None else ""
            exp = f", exposure {r.exposure:.1f} m" if r.exposure is not None else ""
            print(f" {mark} front path {i + 1}: length {r.length:.2f} m{vis}{exp}")
    else:
        print(f"no path found in {planner.iterations} iterations ({elapsed:.2f} s)")
    if args.plot and not args.json:
        print(f"picture written to {where}")
    if plans is not None and not args.json:
        from groundstation.qgc import plans_text

        print(plans_text(plans, files, args.wp_radius))
    return 0


#: planning's parameter names as this command's flags
_FLAGS = {"iterations": "--iterations", "max_iterations": "--max-iterations", "seed": "--seed",
          "method": "--method", "front": "--front"}


def _in_flags(exc: BadParameter | TooLarge) -> str:
    """A planning error worded in this command's flags."""
    if isinstance(exc, TooLarge):
        flag = _FLAGS.get(exc.quantity, exc.quantity)
        raise_ = _FLAGS.get(exc.parameter, exc.parameter)
        return f"{flag} {exc.estimate:.0f} is over the limit of {exc.limit:.0f}; raise {raise_} to allow it, or give --time"
    return f"{_FLAGS.get(exc.name, exc.name)} must be {exc.requirement}, got {exc.value!r}"


def _poses(sol) -> list[list[float]]:
    """The path's sampled poses as [x, y, yaw_deg] rows (empty when none was found)."""
    return [[float(x), float(y), math.degrees(h)] for x, y, h in sol.poses] if sol.found else []


def _write_qgc(target: str, world, poses: np.ndarray, args):
    """The path as one vehicle's plan: home at the start pose, legs thinned to --wp-radius while
    keeping the --radius clearance the path was planned with."""
    from groundstation.qgc import vehicle_plan, write_plans

    if world.origin is None:
        raise SightlinkError(f"--qgc-plan needs the world's geographic origin; world '{world.name}' has none")
    plan = vehicle_plan(world, "vehicle", poses[:, :2], args.wp_radius, clearance=args.radius)
    return [plan], write_plans(target, world, [plan])
