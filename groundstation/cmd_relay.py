"""`relay-map`, `relay-chain`, `relay-tree`: where relays should stand (dissertation ch. 2).

    sightlink-gs relay-map WORLD --operator X,Y --relays M [--grid STEP] [model flags] --save MAP.npz [--json]
    sightlink-gs relay-chain (WORLD --operator X,Y [--grid STEP] [model flags] | --map MAP.npz)
                 --unit X,Y --relays K [--json] [--plot FILE.png] [plan flags]
    sightlink-gs relay-tree WORLD --operator X,Y --unit X,Y [--unit X,Y ...] --relays M [--grid STEP]
                 [model flags] [--method exact|enumerate] [--json] [--plot FILE.png] [plan flags]

Model flags: --model los|radio|logdistance, --alpha, --gamma, --range, and for logdistance
--pl0, --exponent, --tx-power, --antenna-gain, --sensitivity, --attenuation.
Plan flags: --qgc-plan DIR (one plan per relay, relay-1.plan ..., each from the operator's
position to its relay position), --wp-radius M, --clearance M.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from groundstation.args import count, limit_flags, number, plan_flags, point, positive
from groundstation.args import world as load_world
from planning.errors import SightlinkError, TooLarge
from planning.relaymap import MAX_RELAYS

#: link-model flag (its `args` name) -> the `planning.linkmodel.LinkModel` field it sets
MODEL_FLAGS = {
    "model": "kind", "alpha": "alpha", "gamma": "gamma", "range": "range", "pl0": "pl0_db",
    "exponent": "exponent", "tx_power": "tx_power_dbm", "antenna_gain": "antenna_gain_db",
    "sensitivity": "sensitivity_dbm", "attenuation": "attenuation_db_per_m",
}

#: Algorithm 2 refuses to enumerate more relay sets than this
ENUMERATE_LIMIT = 2_000_000

#: most units of one relay tree (the exact solver's tables double with every unit)
MAX_TREE_UNITS = 16



def register(subparsers) -> None:
    p = subparsers.add_parser("relay-map", help="build and save a communication map (Algorithm 1)",
                              description="Build the communication map of an operator position once and "
                                          "save it, so that relay-chain answers any unit position quickly.")
    p.add_argument("world", help="world: built-in name or GeoJSON / map_server YAML file")
    p.add_argument("--operator", type=point, required=True, metavar="X,Y", help="operator position")
    p.add_argument("--relays", type=count(0, MAX_RELAYS), required=True, metavar="M", help="most relays a chain may use")
    _grid_flags(p)
    _model_flags(p)
    limit_flags(p, memory=True)
    p.add_argument("--save", required=True, metavar="MAP.npz", help="where to write the map")
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.set_defaults(handler=run_map)

    p = subparsers.add_parser("relay-chain", help="optimal relay chain from the operator to a unit",
                              description="The least-cost chain of at most K relays from the operator "
                                          "to a unit (eq. 2.4), from a saved map or built on the spot.")
    p.add_argument("world", nargs="?", help="world (not needed with --map)")
    p.add_argument("--operator", type=point, metavar="X,Y", help="operator position (not needed with --map)")
    p.add_argument("--map", metavar="MAP.npz", help="a map saved by relay-map")
    p.add_argument("--unit", type=point, required=True, metavar="X,Y", help="unit position, anywhere in free space")
    p.add_argument("--relays", type=count(0, MAX_RELAYS), required=True, metavar="K", help="most relays the chain may use")
    _grid_flags(p)
    _model_flags(p)
    _output_flags(p)
    limit_flags(p, memory=True)
    p.set_defaults(handler=run_chain)

    p = subparsers.add_parser("relay-tree", help="optimal relay tree from the operator to several units",
                              description="The least-cost tree of at most M relays rooted at the operator "
                                          "with every unit as a leaf (eq. 2.5).")
    p.add_argument("world", help="world: built-in name or GeoJSON / map_server YAML file")
    p.add_argument("--operator", type=point, required=True, metavar="X,Y", help="operator position (the root)")
    p.add_argument("--unit", type=point, action="append", required=True, metavar="X,Y",
                   help="a unit position; repeat for each unit")
    p.add_argument("--relays", type=count(0, MAX_RELAYS), required=True, metavar="M", help="most relays the tree may use")
    p.add_argument("--method", choices=("exact", "enumerate"), default="exact",
                   help="exact: subset DP (default); enumerate: Algorithm 2, small grids only")
    _grid_flags(p)
    _model_flags(p)
    _output_flags(p)
    limit_flags(p, memory=True)
    p.set_defaults(handler=run_tree)


def _grid_flags(p) -> None:
    # STEP is checked where the grid is made, so that STEP <= 0 gets the project's one-line error
    p.add_argument("--grid", type=number, metavar="STEP",
                   help="grid cell side in metres (default: longer side of the world / 32)")
    p.add_argument("--force", action="store_true", help="allow grids over 200,000 nodes")


def _model_flags(p) -> None:
    from planning.linkmodel import LinkModel  # the defaults shown are the model's own

    d = LinkModel()
    g = p.add_argument_group("link model")
    g.add_argument("--model", choices=("los", "radio", "logdistance"), help=f"link cost model (default {d.kind})")
    g.add_argument("--alpha", type=positive, metavar="A", help=f"free-space loss coefficient α (default {d.alpha:g})")
    g.add_argument("--gamma", type=number, metavar="G",
                   help=f"obstacle weight γ per metre, radio model (default {d.gamma:g})")
    g.add_argument("--range", type=positive, metavar="METRES",
                   help="no link at or beyond this distance (default none)")
    g.add_argument("--pl0", type=number, metavar="DB", help=f"logdistance: loss at 1 m in dB (default {d.pl0_db:g})")
    g.add_argument("--exponent", type=positive, metavar="N",
                   help=f"logdistance: path-loss exponent n (default {d.exponent:g})")
    g.add_argument("--tx-power", type=number, metavar="DBM",
                   help=f"logdistance: transmit power dBm (default {d.tx_power_dbm:g})")
    g.add_argument("--antenna-gain", type=number, metavar="DB",
                   help=f"logdistance: both antennas' gain dB (default {d.antenna_gain_db:g})")
    g.add_argument("--sensitivity", type=number, metavar="DBM",
                   help=f"logdistance: receiver sensitivity dBm (default {d.sensitivity_dbm:g})")
    g.add_argument("--attenuation", type=number, metavar="DB_PER_M",
                   help=f"logdistance: dB/m inside obstacles without attenuation_db_per_m "
                        f"(default {d.attenuation_db_per_m:g})")


def _output_flags(p) -> None:
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="draw world, grid, shadow region and links")
    plan_flags(p, what="each relay's drive from the operator to its position")


def _model_given(args) -> list[str]:
    return [f"--{k.replace('_', '-')}" for k in MODEL_FLAGS if getattr(args, k, None) is not None]


def link_model(args):
    """The link model of the flags given; every other parameter keeps LinkModel's default."""
    from planning.linkmodel import LinkModel

    return LinkModel(**{field: getattr(args, flag) for flag, field in MODEL_FLAGS.items()
                        if getattr(args, flag, None) is not None})


class _Progress:
    """Progress of a long build on stderr, only when stderr is a terminal."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.on = sys.stderr.isatty()
        self.last = None

    def __call__(self, stage: str, fraction: float) -> None:
        if not self.on:
            return
        key = (stage, int(fraction * 100))
        if key != self.last:
            self.last = key
            sys.stderr.write(f"\r{self.what}: {stage} {key[1]:3d}%\x1b[K")
            sys.stderr.flush()

    def done(self) -> None:
        if self.on and self.last is not None:
            sys.stderr.write("\r\x1b[K")
            sys.stderr.flush()


def _build(args, world, max_relays: int):
    from planning.relaymap import communication_map

    progress = _Progress("communication map")
    try:
        return communication_map(world, args.operator, max_relays, link_model(args), args.grid, force=args.force,
                                 max_bytes=args.max_memory, progress=progress, clock=time.perf_counter)
    finally:
        progress.done()


def run_map(args) -> int:
    world = load_world(args.world, args)
    built = _build(args, world, args.relays)
    cmap, timing = built.map, dict(built.timing)
    t = time.perf_counter()
    path = Path(args.save)
    try:
        with open(path, "wb") as fp:
            cmap.save(fp)
    except OSError as exc:
        raise SightlinkError(f"cannot write {path}: {exc.strerror}") from None
    timing["save"] = time.perf_counter() - t
    shadow = {str(k): int(len(cmap.shadow(k))) for k in range(cmap.max_relays + 1)}
    out = {
        "map": str(path), "world": world.name, "operator": list(cmap.operator), "max_relays": cmap.max_relays,
        "model": cmap.model.params(), "grid": _grid_json(cmap.grid), "shadow": shadow, "timing": _timing(timing),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"communication map for operator ({_fmt(cmap.operator)}) in world '{world.name}', "
              f"{cmap.grid.n} grid nodes (step {cmap.grid.step:g} m), up to {cmap.max_relays} relays, "
              f"model {cmap.model.kind}: saved to {path}")
        print("nodes the relays cannot serve (shadow region): "
              + ", ".join(f"{k} relays: {v}" for k, v in shadow.items()))
        print(f"built in {timing['build']:.3f} s")
    return 0


def run_chain(args) -> int:
    from planning.relaymap import CommunicationMap, relay_chain

    timing: dict = {}
    if args.map:
        extra = _model_given(args) + (["--grid"] if args.grid is not None else [])
        if extra:
            raise SightlinkError(f"a saved map fixes the link model and grid; drop {' '.join(extra)} "
                                 f"or rebuild the map with relay-map")
        world = load_world(args.world, args) if args.world else None
        t = time.perf_counter()
        cmap = CommunicationMap.read(args.map, world, args.max_memory)
        timing["load"] = time.perf_counter() - t
        if args.operator is not None and np.hypot(*(np.subtract(args.operator, cmap.operator))) > 1e-9:
            raise SightlinkError(f"the map was built for the operator at ({_fmt(cmap.operator)}), "
                                 f"not ({_fmt(args.operator)}); rebuild it with relay-map")
        world = cmap.world
    else:
        if not args.world or args.operator is None:
            raise SightlinkError("relay-chain needs WORLD and --operator, or --map MAP.npz")
        world = load_world(args.world, args)
        progress = _Progress("communication map")
        try:
            res = relay_chain(world, args.operator, args.unit, args.relays, link_model(args), args.grid,
                              force=args.force, max_bytes=args.max_memory, progress=progress,
                              clock=time.perf_counter)
        finally:
            progress.done()
        cmap, chain, timing = res.map, res.chain, dict(res.timing)
    if args.map:
        t = time.perf_counter()
        chain = cmap.chain(args.unit, args.relays)
        timing["chain"] = time.perf_counter() - t
    out = _result_json(chain, cmap.model, cmap.grid, timing)
    out.update(unit=list(chain.unit), operator=list(chain.operator), max_relays=chain.max_relays)
    if not chain.feasible:
        out["message"] = (f"no chain of at most {args.relays} relays reaches the unit at ({_fmt(chain.unit)}): "
                          f"it is in the shadow region")
    note = _outputs(args, world, cmap.model, cmap.grid.points, cmap.shadow(args.relays), chain, [chain.unit], out)
    if args.json:
        print(json.dumps(out))
    elif not chain.feasible:
        print(out["message"])
    else:
        print(f"chain to unit ({_fmt(chain.unit)}) with {chain.relays_used} of at most {args.relays} relays, "
              f"cost {chain.cost:.6g} (model {cmap.model.kind}, {cmap.grid.n} grid nodes)")
        _print_links(chain)
    if note and not args.json:
        print(note)
    return 0


def run_tree(args) -> int:
    from math import comb

    from planning.relaymap import grid_for
    from planning.relaytree import relay_tree, tree_bytes, tree_costs
    from planning.world import require_free

    timing: dict = {}
    if len(args.unit) > MAX_TREE_UNITS:
        raise TooLarge("units of one relay tree", len(args.unit), MAX_TREE_UNITS,
                       hint="the exact tree grows as 2^units; split the units into groups")
    world = load_world(args.world, args)
    require_free(world, args.operator, "operator")
    units = require_free(world, args.unit, "unit")
    t = time.perf_counter()
    # the grid, its dense link costs and the exact tree's tables, estimated before the grid
    # is tiled (a tiny --grid is refused at once, --force or not)
    grid = grid_for(world, args.grid, args.relays, force=args.force, max_bytes=args.max_memory,
                    need=lambda n: tree_bytes(n, len(units), args.relays, args.method))
    timing["grid"] = time.perf_counter() - t
    model = link_model(args)
    if args.method == "enumerate":
        sets = sum(comb(grid.n, k) for k in range(min(args.relays, grid.n) + 1))
        if sets > ENUMERATE_LIMIT:
            raise TooLarge("relay sets to enumerate", sets, ENUMERATE_LIMIT,
                           hint="use --method exact or a larger --grid step")
    progress = _Progress("relay tree")
    # with no relays the grid plays no part: skip its n² link costs
    points = grid.points if args.relays > 0 else grid.points[:0]
    t = time.perf_counter()
    try:
        costs = tree_costs(world, args.operator, units, model, points, progress=progress)
    finally:
        progress.done()
    timing["costs"] = time.perf_counter() - t
    t = time.perf_counter()
    tree = relay_tree(world, args.operator, units, model, points, args.relays, args.method, costs)
    timing["tree"] = time.perf_counter() - t
    out = _result_json(tree, model, grid, timing)
    out.update(units=units.tolist(), operator=list(tree.operator), max_relays=tree.max_relays, method=tree.method)
    if not tree.feasible:
        out["message"] = f"no tree of at most {args.relays} relays reaches every unit"
    from planning.relaymap import CommunicationMap

    shadow = np.zeros(0, np.int64)
    if args.plot:  # the plot shades the nodes that M relays cannot serve as a unit
        cmap = CommunicationMap.build(world, args.operator, model, grid, args.relays,
                                      costs=costs.grid_grid if args.relays > 0 else None)
        shadow = cmap.shadow(args.relays)
    note = _outputs(args, world, model, grid.points, shadow, tree, [tuple(u) for u in units], out)
    if args.json:
        print(json.dumps(out))
    elif not tree.feasible:
        print(out["message"])
    else:
        print(f"tree to {len(units)} units with {tree.relays_used} of at most {args.relays} relays, "
              f"cost {tree.cost:.6g} (model {model.kind}, {grid.n} grid nodes, method {tree.method})")
        _print_links(tree)
    if note and not args.json:
        print(note)
    return 0


# ---------------------------------------------------------------------- output helpers
def _fmt(p) -> str:
    return f"{p[0]:g}, {p[1]:g}"


def _finite(x: float):
    return float(x) if math.isfinite(x) else None


def _grid_json(grid) -> dict:
    return {"step": grid.step, "nodes": grid.n}


def _timing(timing: dict) -> dict:
    return {k: round(v, 6) for k, v in timing.items()}


def _result_json(res, model, grid, timing: dict) -> dict:
    out = {
        "cost": _finite(res.cost),
        "feasible": bool(res.feasible),
        "relays": res.relays.tolist(),
        "relays_used": res.relays_used,
        "links": res.links.tolist(),
        "link_costs": [float(c) for c in res.link_costs],
        "model": model.params(),
        "grid": _grid_json(grid),
        "timing": _timing(timing),
    }
    if model.kind == "logdistance":
        out["link_loss_db"] = [model.budget_db + 10 * math.log10(c) for c in res.link_costs]
    return out


def _print_links(res) -> None:
    for (a, b), c in zip(res.links, res.link_costs):
        print(f"  ({_fmt(a)}) -> ({_fmt(b)})  cost {c:.6g}")


def _outputs(args, world, model, points, shadow, res, units, out: dict) -> str | None:
    """The picture and the plans asked for; the plans' lines for the text output (or None)."""
    if args.plot:
        from groundstation.plot_relay import plot_relays

        plot_relays(args.plot, world, points, shadow, res, units, model)
    if args.qgc_plan:
        if not res.feasible:
            raise SightlinkError("no relay positions to write: the units cannot be served")
        from groundstation.qgc import plans_json, plans_text, relay_plans, write_plans

        if world.origin is None:
            raise SightlinkError(f"--qgc-plan needs the world's geographic origin; world '{world.name}' has none")
        relays = res.relays.reshape(-1, 2) if res.relays_used else np.zeros((0, 2))
        if not len(relays):
            raise SightlinkError("no relay positions to write: the operator reaches the units without relays")
        plans = relay_plans(world, np.asarray(res.operator, float), relays, args.wp_radius, args.clearance)
        files = write_plans(args.qgc_plan, world, plans)
        out["qgc_plans"] = plans_json(plans, files)
        return plans_text(plans, files, args.wp_radius)
    return None
