"""`sightlink-gs safety`: construction plans scored for struck-by risk (dissertation ch. 4).

    sightlink-gs safety SCENARIO --plans [--limit N] [--json]
    sightlink-gs safety SCENARIO [--variants] [--limit N] [--workers N | --scheduler ADDRESS]
                 [--json] [--report DIR]
    sightlink-gs safety select PLANS.csv [--json]

SCENARIO is a TOML file or a built-in name (two_buildings, depot). The first form lists the
plans (topological orders) and counts them; the second simulates every plan (and its
variants) and chooses one; `select` runs the choice alone on figures the user has.
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from pathlib import Path

from groundstation.args import count
from planning import inputs
from planning.errors import SightlinkError

#: scenario files larger than this are refused before parsing
MAX_SCENARIO_BYTES = 1_000_000
#: plans simulated when --limit is not given
DEFAULT_LIMIT = 1000


def register(sub) -> None:
    p = sub.add_parser(
        "safety", help="construction plans simulated and scored for struck-by risk (ch. 4)",
        description="List the plans of a construction scenario, simulate them with their equipment and "
                    "workers, score the struck-by risk and choose the plan that balances cost, risk and "
                    "duration; or, as `safety select PLANS.csv`, choose among figures you already have.")
    p.add_argument("scenario", help="scenario TOML file or built-in name (two_buildings, depot); or `select`")
    p.add_argument("csv", nargs="?", help="with `select`: a CSV with header plan,cost,risk,duration[,mean_risk,std_risk]")
    p.add_argument("--plans", action="store_true", help="list and count the plans, simulate nothing")
    p.add_argument("--limit", type=count(1), default=DEFAULT_LIMIT, metavar="N",
                   help=f"most plans listed or simulated (default {DEFAULT_LIMIT}); the count is always exact")
    p.add_argument("--variants", action="store_true",
                   help="also simulate each plan with more equipment, moved places and faster equipment")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=count(1), default=1, metavar="N", help="local processes (default 1)")
    where.add_argument("--scheduler", metavar="ADDRESS", help="a dask.distributed scheduler, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.add_argument("--report", metavar="DIR", help="write DIR/report.html with heatmaps and curves")
    p.set_defaults(handler=run)


# ------------------------------------------------------------------ inputs
def read_toml(path: Path) -> dict:
    """A TOML file as a mapping, read through planning.inputs (a regular file of at most
    MAX_SCENARIO_BYTES, bounded nesting, finite numbers); errors name the file."""
    return inputs.read_toml(path, what="scenario", max_bytes=MAX_SCENARIO_BYTES)


def load_scenario(spec: str):
    """A checked Scenario from a built-in name or a TOML file."""
    from planning.safety import BUILTIN_SCENARIOS, check_scenario, parse_scenario

    if spec in BUILTIN_SCENARIOS and not Path(spec).exists():
        from importlib.resources import files

        path = Path(str(files("planning.safety") / "data" / f"{spec}.toml"))
    else:
        path = Path(spec)
    sc = parse_scenario(read_toml(path), name=path.stem)
    check_scenario(sc)
    return sc


def read_figures(path: str):
    """The rows of a PLANS.csv as Figures; a bad row gives one line naming it."""
    from planning.safety.scores import Figures

    required = ["plan", "cost", "risk", "duration"]
    text = inputs.read_text(path, what="plans file", max_bytes=MAX_SCENARIO_BYTES * 64)
    rows = list(csv.reader(io.StringIO(text, newline="")))
    if not rows:
        raise SightlinkError(f"{path}: empty; expected the header {','.join(required)}")
    header = [h.strip() for h in rows[0]]
    if header[:4] != required or header[4:] not in ([], ["mean_risk", "std_risk"]):
        raise SightlinkError(f"{path}: header must be {','.join(required)}[,mean_risk,std_risk], got {','.join(header)}")
    out = []
    for line, row in enumerate(rows[1:], 2):
        if not any(c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise SightlinkError(f"{path} line {line}: expected {len(header)} fields, got {len(row)}")
        vals = []
        for name, cell in zip(header[1:], row[1:]):
            try:
                v = float(cell)
            except ValueError:
                raise SightlinkError(f"{path} line {line}: {name} {cell!r} is not a number") from None
            if not math.isfinite(v) or v < 0:
                raise SightlinkError(f"{path} line {line}: {name} must be a finite number >= 0, got {cell}")
            vals.append(v)
        extra = dict(zip(header[4:], vals[3:]))
        out.append(Figures(row[0].strip(), vals[0], vals[1], vals[2], extra.get("mean_risk"), extra.get("std_risk")))
    if not out:
        raise SightlinkError(f"{path}: no plans")
    return out


# ------------------------------------------------------------------ progress
class _Progress:
    """A bar over plans on stderr, only when stderr is a terminal."""

    def __init__(self, what: str):
        self.what, self.on = what, sys.stderr.isatty()

    def __call__(self, done: int, total: int) -> None:
        if self.on:
            w = 30
            k = int(w * done / max(total, 1))
            sys.stderr.write(f"\r{self.what} [{'#' * k}{'.' * (w - k)}] {done}/{total}")
            sys.stderr.flush()

    def close(self) -> None:
        if self.on:
            sys.stderr.write("\n")


# ------------------------------------------------------------------ commands
def run(args) -> int:
    if args.scenario == "select":
        if not args.csv:
            raise SightlinkError("safety select needs PLANS.csv")
        return run_select(args)
    if args.csv:
        raise SightlinkError(f"unexpected argument {args.csv!r} (only `safety select` takes a CSV)")
    sc = load_scenario(args.scenario)
    if args.plans:
        return run_list(args, sc)
    return run_all(args, sc)


def _count(sc):
    """The exact number of plans, or None when the graph is too large to count."""
    from planning.errors import TooLarge
    from planning.safety import count_orders

    try:
        return count_orders(sc.graph)
    except TooLarge:
        return None


def run_list(args, sc) -> int:
    from planning.safety import make_plans

    plans = list(make_plans(sc.graph, args.limit))
    total = _count(sc)
    if args.json:
        print(json.dumps({"scenario": sc.name, "count": total, "listed": len(plans), "limit": args.limit,
                          "plans": [{"plan": p.name, "order": list(p.order), "queues": [list(q) for q in p.queues]}
                                    for p in plans]}, indent=2))
        return 0
    if total is None:
        print(f"{sc.name}: too many activities to count the plans; first {len(plans)} listed")
    else:
        print(f"{sc.name}: {total} plan{'s' if total != 1 else ''}" + (f", first {len(plans)} listed" if len(plans) < total else ""))
    for p in plans:
        print(f"  {p.name:>6}  {' -> '.join(p.order):<40}  queues " + " | ".join("+".join(q) for q in p.queues))
    return 0


def _submitter(args):
    """(submit, tasks, close): in-process, a local process pool, or a dask.distributed client."""
    if args.scheduler:
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise SightlinkError("--scheduler needs dask.distributed: pip install 'sightlink[cluster]'") from None
        try:
            client = Client(args.scheduler, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SightlinkError(f"cannot reach the dask scheduler {args.scheduler} ({exc})") from None
        n = max(1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()))

        def submit(fn, tasks):
            for fut in as_completed(client.map(fn, tasks, pure=False)):
                yield fut.result()

        return submit, 4 * n, client.close
    if args.workers == 1:
        return map, 1, lambda: None
    from concurrent.futures import ProcessPoolExecutor, as_completed as done

    pool = ProcessPoolExecutor(max_workers=args.workers)

    def submit(fn, tasks):
        for fut in done([pool.submit(fn, t) for t in tasks]):
            yield fut.result()

    return submit, 4 * args.workers, pool.shutdown


def run_all(args, sc) -> int:
    from planning.safety import choose, make_plans, run_plans, variants_of

    total = _count(sc)
    plans = list(make_plans(sc.graph, args.limit))
    kinds = variants_of(sc, args.variants)
    submit, tasks, close = _submitter(args)
    bar = _Progress("plans")
    try:
        results = run_plans(sc, plans, kinds, submit=submit, tasks=tasks, detail=bool(args.report), progress=bar)
    finally:
        bar.close()
        close()
    choice = choose(results, sc.safety.d)
    if args.report:
        from groundstation.plot_safety import write_report

        write_report(Path(args.report), sc, results, choice)
    if args.json:
        print(json.dumps(_as_json(sc, total, plans, kinds, results, choice), indent=2))
    else:
        _print_table(sc, total, plans, results, choice)
        if args.report:
            print(f"report: {Path(args.report) / 'report.html'}")
    return 0


def run_select(args) -> int:
    from planning.safety import choose_plan

    choice = choose_plan(read_figures(args.csv))
    if args.json:
        print(json.dumps(choice.as_dict(), indent=2))
        return 0
    _print_choice(choice)
    return 0


# ------------------------------------------------------------------ output
def _num(v: float):
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


def _as_json(sc, total, plans, kinds, results, choice) -> dict:
    from planning.safety.run import describe_variant, same_as

    same = same_as(results)
    return {
        "scenario": sc.name, "orders": total, "evaluated": len(plans), "variants": list(kinds),
        "variant_changes": {k: describe_variant(sc, k) for k in kinds},
        "plans": [{"plan": r.name, "order_of": r.plan, "variant": r.variant, "order": list(r.order),
                   "queues": [list(q) for q in r.queues], "feasible": r.feasible, "reason": r.reason,
                   "cost": _num(r.cost), "risk": _num(r.risk), "risk_simulated": _num(r.risk_simulated),
                   "mean_risk": _num(r.mean_risk), "std_risk": _num(r.std_risk), "duration": _num(r.duration),
                   "units": r.units, "same_as": same[r.name]} for r in results],
        "selection": choice.as_dict() if choice else None,
    }


def _print_choice(choice) -> None:
    names = list(choice.objectives)
    head = "  ".join(f"{n:>10}" for n in names) + "  " + "  ".join(f"{n[:8] + '/n':>10}" for n in names)
    print(f"  {'plan':<22}{head}  {'distance':>8}  domination")
    for p in choice.plans:
        vals = "  ".join(f"{p.values[n]:>10.4g}" for n in names)
        norm = "  ".join(f"{p.normalised[n]:>10.3f}" for n in names)
        dom = "dominated by " + ", ".join(p.dominated_by) if p.dominated_by else "not dominated"
        mark = " <- selected" if p.plan == choice.selected else ""
        print(f"  {p.plan:<22}{vals}  {norm}  {p.distance:>8.3f}  {dom}{mark}")
    print(f"non-dominated: {', '.join(choice.non_dominated)}")
    print(f"phi (median risk of the non-dominated plans) = {choice.phi:.6g} (normalised {choice.phi_normalised:.3f}); "
          f"candidates: {', '.join(choice.candidates)}")
    print(f"selected: {choice.selected}")


def _print_table(sc, total, plans, results, choice) -> None:
    from planning.safety.run import describe_variant, same_as

    print(f"{sc.name}: {total if total is not None else 'uncounted'} plans, {len(plans)} simulated")
    for kind in dict.fromkeys(r.variant for r in results):
        if kind != "original":
            print(f"  variant {kind}: {describe_variant(sc, kind)}")
    same = {k: v for k, v in same_as(results).items() if v}
    if same:
        print("  same queues, same figures: " + ", ".join(f"{k} = {v}" for k, v in same.items()))
    for r in results:
        if not r.feasible:
            print(f"  {r.name:<22} infeasible: {r.reason}")
    if choice is None:
        print("no feasible plan")
        return
    _print_choice(choice)
