"""`check`, `recover`, `place`: line-of-sight networks of vehicles and units (chapter 3).

Positions come from repeated `--vehicle X,Y` / `--unit X,Y` flags and/or `--state FILE`.
Indices in the output follow the order: the state file's entries first, then the flags.

State file (JSON)::

    {"vehicles": [{"id": "rover-1", "x": 12.0, "y": 30.5, "heading": 0.0}, ...],
     "units":    [{"id": "unit-7", "x": 80.0, "y": 41.0}, ...],
     "operator": {"x": 0.0, "y": 0.0}}

`id` is optional (default: the index as text), `heading` (radians) and `operator` are
optional and unused here. Unknown keys are ignored.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from groundstation.args import count, limit_flags, plan_flags, point, positive
from groundstation.args import world as load_world
from planning import inputs
from planning.errors import SightlinkError, TooLarge

if TYPE_CHECKING:  # the planning modules are imported when a command runs
    from planning.network import NetworkCheck
    from planning.placement import Placement
    from planning.recovery import Move, Recovery

#: largest state file read, in bytes
MAX_STATE_BYTES = 16 << 20
#: most vehicles or units in one state (the network's graphs are dense)
MAX_ENTRIES = 10_000
#: default most units `place` takes: the visibility decomposition has about units² faces
MAX_PLACE_UNITS = 120


STATE_HELP = """state file (--state), JSON; indices follow its order, then the flags':
  {"vehicles": [{"id": "rover-1", "x": 12.0, "y": 30.5, "heading": 0.0}, ...],
   "units":    [{"id": "unit-7", "x": 80.0, "y": 41.0}, ...]}
  id is optional (default: the index); heading and other keys are ignored."""


def register(subparsers) -> None:
    kw = dict(epilog=STATE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p = subparsers.add_parser("check", help="is the line-of-sight network valid? (Algorithm 3)",
                              description="Check that every unit is seen by a vehicle and the "
                              "vehicles form one connected relay network.", **kw)
    _state_args(p)
    p.set_defaults(handler=run_check)

    p = subparsers.add_parser("recover", help="single-vehicle moves that reconnect strayed "
                              "units (Algorithm 5)", description="For each disconnected unit, "
                              "the cheapest vehicle move that makes the network valid again.",
                              **kw)
    _state_args(p)
    p.add_argument("--piece", choices=("largest", "cheapest"), default="largest",
                   help="goal region of a vehicle: the largest piece of its region (eq. 3.9, "
                   "default) or the piece cheapest to reach")
    p.set_defaults(handler=run_recover)

    p = subparsers.add_parser("place", help="regions for N vehicles serving the units, and a "
                              "patrol (Algorithm 6)", description="Decompose free space by the "
                              "units' visibility polygons, choose regions by greedy set cover, "
                              "assign vehicles and plan a patrol for the last vehicle.", **kw)
    _common(p)
    p.add_argument("--unit", type=point, action="append", default=[], metavar="X,Y",
                   help="a unit position (repeat)")
    p.add_argument("--state", metavar="STATE.json", help="units (and the vehicle count) from a state file (format below)")
    p.add_argument("--vehicles", type=count(1, MAX_ENTRIES), metavar="N",
                   help="number of vehicles available (default: as many as the state file lists)")
    p.add_argument("--max-units", type=count(1, MAX_ENTRIES), default=MAX_PLACE_UNITS, metavar="N",
                   help=f"refuse more than N units (default {MAX_PLACE_UNITS}; the work grows as units²)")
    plan_flags(p, what="each vehicle's drive to its place (and the patrol, repeated)")
    p.add_argument("--home", type=point, metavar="X,Y",
                   help="with --qgc-plan: where the vehicles start when the state file gives no vehicle positions")
    p.set_defaults(handler=run_place)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("world", help="built-in world name, GeoJSON file or map_server YAML")
    p.add_argument("--range", type=positive, default=None, metavar="R",
                   help="line-of-sight range in metres (default: unlimited)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="draw the result to a PNG file")
    limit_flags(p)


def _state_args(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--vehicle", type=point, action="append", default=[], metavar="X,Y",
                   help="a vehicle position (repeat)")
    p.add_argument("--unit", type=point, action="append", default=[], metavar="X,Y",
                   help="a unit position (repeat)")
    p.add_argument("--state", metavar="STATE.json",
                   help="vehicles and units from a state file (format below)")


# --------------------------------------------------------------------------- input


def _entries(obj: dict, key: str, path: str) -> tuple[list[str], list[tuple[float, float]]]:
    items = obj.get(key, [])
    if not isinstance(items, list):
        raise SightlinkError(f"{path}: '{key}' must be a list")
    if len(items) > MAX_ENTRIES:
        raise TooLarge(f"{key} in the state file", len(items), MAX_ENTRIES)
    ids, xy = [], []
    for k, item in enumerate(items):
        if not isinstance(item, dict):
            raise SightlinkError(f"{path}: {key}[{k}] must be an object with x and y")
        try:
            x, y = (inputs.finite(item[c], c, -1e9, 1e9) for c in ("x", "y"))
        except KeyError as exc:
            raise SightlinkError(f"{path}: {key}[{k}] has no '{exc.args[0]}'") from None
        except SightlinkError as exc:
            raise SightlinkError(f"{path}: {key}[{k}]: {exc}") from None
        ident = item.get("id", k)
        if isinstance(ident, bool) or not isinstance(ident, (str, int)) or len(str(ident)) > 64:
            raise SightlinkError(f"{path}: {key}[{k}] id must be a short string or number")
        ids.append(str(ident))
        xy.append((x, y))
    return ids, xy


def read_state(path: str | None) -> dict[str, tuple[list[str], list[tuple[float, float]]]]:
    """Vehicles and units (ids, positions) of a state file; empty lists without one."""
    if path is None:
        return {"vehicles": ([], []), "units": ([], [])}
    obj = inputs.read_json(path, what="state file", max_bytes=MAX_STATE_BYTES)
    if not isinstance(obj, dict):
        raise SightlinkError(f"{path}: expected a JSON object with 'vehicles' and 'units'")
    return {key: _entries(obj, key, path) for key in ("vehicles", "units")}


def _positions(state, key: str, flags: list) -> tuple[list[str], np.ndarray]:
    ids, xy = state[key]
    ids = list(ids) + [str(len(ids) + k) for k in range(len(flags))]
    pts = np.asarray(list(xy) + [tuple(f) for f in flags], dtype=float).reshape(-1, 2)
    if len(set(ids)) != len(ids):
        raise SightlinkError(f"duplicate {key[:-1]} ids: {sorted(i for i in set(ids) if ids.count(i) > 1)}")
    return ids, pts


def _load(args) -> tuple[Any, list[str], np.ndarray, list[str], np.ndarray]:
    state = read_state(args.state)  # the cheap checks first
    vid, q = _positions(state, "vehicles", args.vehicle)
    uid, r = _positions(state, "units", args.unit)
    world = load_world(args.world, args)
    if len(q) == 0:
        raise SightlinkError("no vehicles: give --vehicle X,Y or --state FILE")
    return world, vid, q, uid, r


def _xy(a) -> list:
    return np.asarray(a, dtype=float).tolist()


# --------------------------------------------------------------------------- check


def check_json(result: "NetworkCheck", vid: list[str], uid: list[str], rng) -> dict:
    return {
        "valid": result.valid,
        "relay_connected": result.relay_connected,
        "union_connected": result.union_connected,
        "lambda2_relay": result.lambda2_relay,
        "lambda2_union": result.lambda2_union,
        "disconnected_units": list(result.disconnected_units),
        "hard_constrained": {str(i): list(h) for i, h in enumerate(result.hard_constrained)},
        "components": [list(c) for c in result.components],
        "vehicle_ids": vid,
        "unit_ids": uid,
        "range": rng,
    }


def _lam(v: float | None) -> str:
    return "undefined (one node)" if v is None else f"{v:.4f}"


def run_check(args) -> int:
    from planning.network import check_network

    world, vid, q, uid, r = _load(args)
    result = check_network(world, q, r, sight_range=args.range)
    if args.plot:
        from groundstation.plot_network import plot_check
        plot_check(world, q, r, result, args.plot, sight_range=args.range)
    if args.json:
        print(json.dumps(check_json(result, vid, uid, args.range)))
    else:
        print(f"valid: {'yes' if result.valid else 'no'}")
        print(f"relay network: {'connected' if result.relay_connected else 'disconnected'}, "
              f"λ₂(G_A) = {_lam(result.lambda2_relay)}, λ₂(G) = {_lam(result.lambda2_union)}")
        print("components: " + "; ".join(",".join(vid[i] for i in c) for c in result.components))
        d = result.disconnected_units
        print(f"disconnected units: {', '.join(uid[j] for j in d) if d else 'none'}")
        for i, h in enumerate(result.hard_constrained):
            if h:
                print(f"vehicle {vid[i]} alone sees: {', '.join(uid[j] for j in h)}")
    return 0


# --------------------------------------------------------------------------- recover


def _move_json(m: "Move") -> dict:
    from shapely.geometry import mapping

    return {
        "unit": m.unit,
        "vehicle": m.vehicle,
        "goal_region": mapping(m.goal_region),
        "goal": _xy(m.goal),
        "path": _xy(m.path),
        "motion_cost": float(m.motion_cost),
    }


def recover_json(res: "Recovery", vid: list[str], uid: list[str], rng) -> dict:
    first = _move_json(res.moves[0]) if res.moves else {
        "unit": None, "vehicle": None, "goal_region": None, "goal": None, "path": None,
        "motion_cost": None}
    return {
        "recoverable": res.recoverable,
        **first,
        "remaining": list(res.remaining),
        "moves": [_move_json(m) for m in res.moves],
        "valid_before": res.initial.valid,
        "vehicles_after": _xy(res.vehicles),
        "vehicle_ids": vid,
        "unit_ids": uid,
        "range": rng,
    }


def run_recover(args) -> int:
    from planning.recovery import recover

    world, vid, q, uid, r = _load(args)
    res = recover(world, q, r, sight_range=args.range, piece=args.piece)
    if args.plot:
        from groundstation.plot_network import plot_recovery
        plot_recovery(world, q, r, res, args.plot, sight_range=args.range)
    if args.json:
        print(json.dumps(recover_json(res, vid, uid, args.range)))
        return 0
    if res.initial.valid:
        print("the network is already valid: nothing to move")
        return 0
    for m in res.moves:
        what = f"unit {uid[m.unit]}" if m.unit is not None else "the relay network"
        print(f"move vehicle {vid[m.vehicle]} to ({m.goal[0]:.2f}, {m.goal[1]:.2f}) for {what}: "
              f"path of {len(m.path)} points, cost {m.motion_cost:.2f}, goal region "
              f"{m.goal_region.area:.1f} m²")
    if res.remaining:
        print("no single-vehicle move reconnects: " + ", ".join(uid[j] for j in res.remaining))
    print(f"recoverable: {'yes' if res.recoverable else 'no'}")
    return 0


# --------------------------------------------------------------------------- place


def place_json(pl: "Placement", uid: list[str], rng) -> dict:
    from shapely.geometry import mapping

    patrol = pl.patrol
    return {
        "regions": [mapping(g.polygon) for g in pl.regions],
        "covers": [list(g.covers) for g in pl.regions],
        "scores": [g.score for g in pl.regions],
        "case": pl.case,
        "assignments": [{"vehicle": a.vehicle, "region": a.region, "goal": _xy(a.goal),
                         "patrol": a.patrol} for a in pl.assignments],
        "components": [list(c) for c in pl.components],
        "patrol": _xy(patrol.path) if patrol is not None and patrol.path is not None else None,
        "patrol_cost": None if patrol is None or not math.isfinite(patrol.cost) else patrol.cost,
        "patrol_nodes": None if patrol is None else [
            {"kind": kind, "members": list(members)} for kind, members in
            (patrol.node_kind[v] for v in patrol.order[:-1])],
        "unit_ids": uid,
        "range": rng,
    }


def run_place(args) -> int:
    from planning.placement import place

    state = read_state(args.state)
    uid, r = _positions(state, "units", args.unit)
    if len(r) == 0:
        raise SightlinkError("no units: give --unit X,Y or --state FILE")
    if len(r) > args.max_units:
        raise TooLarge("units to place", len(r), args.max_units, parameter="max_units",
                       hint="the visibility decomposition grows as units²; place groups of units apart")
    world = load_world(args.world, args)
    n = args.vehicles if args.vehicles is not None else len(state["vehicles"][0])
    if n == 0:
        raise SightlinkError("how many vehicles? give --vehicles N (or a state file with vehicles)")
    plans = None
    if args.qgc_plan:
        pl, plans = _place_plans(args, world, state, uid, r, n)
    else:
        pl = place(world, r, n, sight_range=args.range)
    if args.plot:
        from groundstation.plot_network import plot_placement
        plot_placement(world, r, pl, args.plot)
    if args.json:
        out = place_json(pl, uid, args.range)
        if plans is not None:
            out["qgc_plans"] = plans[0]
        print(json.dumps(out))
        return 0
    print(f"{len(pl.faces)} faces, {len(pl.regions)} regions chosen (case: {pl.case})")
    for k, g in enumerate(pl.regions):
        print(f"region {k}: serves {', '.join(uid[j] for j in g.covers)} "
              f"({g.polygon.area:.1f} m²)")
    for a in pl.assignments:
        role = "patrols" if a.patrol else f"stands in region {a.region}"
        print(f"vehicle {a.vehicle} {role}, at ({a.goal[0]:.2f}, {a.goal[1]:.2f})")
    if pl.patrol is not None:
        cost = pl.patrol.cost
        if not math.isfinite(cost):
            print(f"patrol: {len(pl.patrol.order) - 1} polygons, some unreachable")
        elif cost == 0.0:
            print("patrol: one spot sees every component and region: the last vehicle stands "
                  "there as a static relay")
        else:
            print(f"patrol: {len(pl.patrol.order) - 1} polygons, tour of {cost:.1f} m")
    if plans is not None:
        print(plans[1])
    return 0


def _closed_tour(world, pl, clearance: float) -> np.ndarray | None:
    """The placement's patrol tour, closed back onto its first point (collision-free), or None."""
    from groundstation.qgc import free_path

    if pl.patrol is None or pl.patrol.path is None or len(pl.patrol.path) < 2:
        return None
    tour = np.asarray(pl.patrol.path, float)
    back = free_path(world, tour[-1], tour[0], clearance)
    return None if back is None else np.vstack([tour, back[1:]])


def _place_plans(args, world, state, uid: list[str], r: np.ndarray, n: int):
    """Algorithm 6 as the fleet would be dispatched (`planning.dispatch`: real vehicles matched to
    the placement's points, collision-free paths), then one plan per moving vehicle.

    Returns the placement and ``(qgc_plans JSON, text lines)``.
    """
    from groundstation.qgc import plans_json, plans_text, vehicle_plan, write_plans
    from planning.dispatch import dispatch

    if world.origin is None:
        raise SightlinkError(f"--qgc-plan needs the world's geographic origin; world '{world.name}' has none")
    vid, q = _positions(state, "vehicles", [])
    if len(q):
        if args.vehicles is not None and args.vehicles != len(q):
            raise SightlinkError(f"--vehicles {args.vehicles}, but the state file places {len(q)} vehicles: "
                                 f"the plans start where they stand")
        if args.home is not None:
            raise SightlinkError("--home: the state file already says where the vehicles stand")
    elif args.home is not None:
        vid, q = [f"vehicle-{k + 1}" for k in range(n)], np.repeat(np.asarray(args.home, float)[None], n, 0)
    else:
        raise SightlinkError("--qgc-plan needs where the vehicles start: a --state file with vehicles, or --home X,Y")
    from planning.world import require_free

    require_free(world, q, "vehicle")
    d = dispatch(world, {k: tuple(p) for k, p in enumerate(q)}, {k: tuple(p) for k, p in enumerate(r)},
                 sight_range=args.range, clearance=args.clearance)
    if d.unsafe or d.unreachable:
        bad = sorted(set(d.unsafe) | set(d.unreachable))
        raise SightlinkError(f"no collision-free drive for vehicle(s) {', '.join(vid[k] for k in bad)}")
    plans = []
    tour = _closed_tour(world, d.placement, args.clearance)
    for o in d.orders:
        path = np.vstack([q[o.vehicle][None], np.asarray(o.waypoints, float)])
        loop = None
        if o.patrol and tour is not None:
            # the order drives to the tour's start, then along it: fly the approach once and
            # the closed tour for ever
            at = np.flatnonzero(np.hypot(*(path - np.asarray(o.goal)).T) <= 1e-6)
            path, loop = (path[: int(at[0]) + 1], tour) if len(at) else (path, None)
        plans.append(vehicle_plan(world, vid[o.vehicle], path, args.wp_radius, args.clearance, tour=loop))
    files = write_plans(args.qgc_plan, world, plans)
    return d.placement, (plans_json(plans, files), plans_text(plans, files, args.wp_radius))
