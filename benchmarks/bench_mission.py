"""Whole-mission figures (issue 13, item 4): repair against no repair, and a lossy radio.

    python benchmarks/bench_mission.py            # urban, 4 rovers, 8 nomadic units, 600 s, 5 seeds
    python benchmarks/bench_mission.py --quick    # 120 s, 1 seed
    python benchmarks/bench_mission.py --json     # the table as one JSON line too

Each configuration runs `sightlink-sim mission` (`sim.mission.run_mission`, every member a
process) once per seed:

- "repair":     Zenoh, the rovers' local recovery on;
- "no repair":  the same missions (same seeds, same unit motion) with recovery off;
- "xbee 20 %":  XBee only, 20 % of the radio transmissions lost, recovery on.

Per configuration: the valid-time fraction (ground truth), median detection and repair times,
repair success, repairs tried / handed to the ground station, and messages per repair. The
headline is the ratio of the valid-time fractions with and without repair. Medians over
seeds; these are figures of a simulation on a shared machine, so the load is printed.

Repair success is counted two ways, over the disconnections a single move can fix:

- per unit (the auction's events): a unit goes out of every vehicle's sight; it is fixable
  when, in the true state at that instant, some vehicle has a non-empty goal region for it
  (`planning.recovery.feasible_region`: the unit seen, every unit seen now still seen, the
  relay network connected); it succeeds when the unit is in sight again before the mission
  ends (the median time that took is printed too);
- per network episode: the true state turns invalid; fixable when Algorithm 5 on the true
  state (`planning.recovery.recover`) makes it valid with one vehicle's move; it succeeds when
  the state is valid again before the mission ends. With eight roaming units another unit
  often strays while one is repaired, so an episode can outlast many successful repairs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from planning.errors import SightlinkError  # noqa: E402
from sim.mission import MissionSpec, run_mission  # noqa: E402
from sim.mission.truth import episodes  # noqa: E402

CONFIGS = {
    "repair": dict(transport="zenoh", repair=True),
    "no repair": dict(transport="zenoh", repair=False),
    "xbee 20 %": dict(transport="xbee", loss=0.2, repair=True),
}


def true_state(report, start: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The true (vehicles, units) positions at the trace instant of `start`; None if unknown."""
    k = int(np.searchsorted(report.truth.times, start))
    n = len(report.vehicle_ids)
    q, r = report.trace[k, :n], report.trace[k, n:]
    return (q, r) if np.isfinite(q).all() and np.isfinite(r).all() else None


def fixable(world, report, start: float, range_m: float | None) -> bool | None:
    """Does one vehicle's move (Algorithm 5) make the true state at `start` valid? None: unknown."""
    from planning.recovery import recover

    state = true_state(report, start)
    if state is None:
        return None
    try:
        rec = recover(world, *state, range=range_m)
    except SightlinkError:
        return None
    return bool(rec.recoverable and len(rec.moves) == 1)


def unit_fixable(world, report, start: float, j: int, range_m: float | None) -> bool | None:
    """Does some vehicle have a goal region for unit index `j` in the true state at `start`?"""
    from planning.network import evaluate_graphs, graph_edges
    from planning.recovery import VisibilityCache, feasible_region, goal_pieces, region_margin

    state = true_state(report, start)
    if state is None:
        return None
    q, r = state
    try:
        # one network check and one visibility cache serve every vehicle's region
        check = evaluate_graphs(*graph_edges(world, q, r, range_m))
        polygons = VisibilityCache(world, range_m)
        return any(goal_pieces(feasible_region(world, q, r, i, (j,), range=range_m, check=check,
                                               polygons=polygons), region_margin(world))
                   for i in range(len(q)))
    except SightlinkError:
        return None


def unit_outages(report) -> list[tuple[int, float, float | None]]:
    """(unit index, first instant out of every vehicle's sight, first instant back or None)."""
    t = report.truth.times
    return [(j, s, e) for j, u in enumerate(report.unit_ids)
            for s, e in episodes(t, [u not in lost for lost in report.truth.uncovered]) if s > t[0]]


def figures(world, report) -> dict:
    events = episodes(report.truth.times, report.truth.valid)
    fix = [(s, e) for s, e in events if fixable(world, report, s, report.range)]
    outages = [(s, e) for j, s, e in unit_outages(report) if unit_fixable(world, report, s, j, report.range)]
    total = sum(m["count"] for m in report.messages.values())
    tried = report.repairs["tried"]
    return {
        "valid_fraction": report.valid_fraction,
        "agreement": report.protocol_agreement,
        "disconnections": report.disconnections,
        "fixable": len(fix),
        "fixed": sum(1 for _, e in fix if e is not None),
        "unit_fixable": len(outages),
        "unit_fixed": sum(1 for _, e in outages if e is not None),
        "unit_back_s": [e - s for s, e in outages if e is not None],
        "detection_s": report.detection_delay_s["median"],
        "repair_s": report.repair_time_s["median"],
        "tried": tried,
        "to_gs": report.repairs["to_ground_station"],
        "messages_per_repair": total / tried if tried else None,
        "success": report.success,
        "wall_s": report.wall_s,
    }


def _median(values):
    x = [v for v in values if v is not None]
    return float(np.median(x)) if x else None


def main(quick: bool = False, emit_json: bool = False) -> dict:
    from planning.loaders import load_world

    seeds = [1] if quick else [1, 2, 3, 4, 5]
    duration = 120.0 if quick else 600.0
    speedup = 8.0 if quick else 10.0
    world = load_world("urban")
    print(f"mission figures: urban, 4 rovers, 8 nomadic units, {duration:g} s simulated at {speedup:g}x, "
          f"seeds {seeds}; load {os.getloadavg()[0]:.2f}", flush=True)
    out: dict[str, dict] = {}
    for name, cfg in CONFIGS.items():
        runs = []
        for seed in seeds:
            spec = MissionSpec(world="urban", duration_s=duration, speedup=speedup, seed=seed, vehicles=4, units=8,
                               mobility="nomadic", range_m=60.0, **cfg)
            t0 = time.monotonic()
            try:
                report = run_mission(spec)
            except SightlinkError as exc:
                print(f"  {name}, seed {seed}: did not run: {exc}", flush=True)
                continue
            f = figures(world, report)
            runs.append(f)
            print(f"  {name}, seed {seed}: valid {100 * f['valid_fraction']:.1f} %, {f['disconnections']} "
                  f"disconnections ({f['fixable']} fixable by one move, {f['fixed']} fixed), unit outages "
                  f"fixable {f['unit_fixable']}, back in sight {f['unit_fixed']}; repairs tried "
                  f"{f['tried']}, {time.monotonic() - t0:.0f} s wall", flush=True)
        fixable_total = sum(r["fixable"] for r in runs)
        unit_total = sum(r["unit_fixable"] for r in runs)
        out[name] = {
            "runs": len(runs),
            "valid_fraction": _median(r["valid_fraction"] for r in runs),
            "agreement": _median(r["agreement"] for r in runs),
            "detection_s": _median(r["detection_s"] for r in runs),
            "repair_s": _median(r["repair_s"] for r in runs),
            "repair_success": (sum(r["fixed"] for r in runs) / fixable_total) if fixable_total else None,
            "unit_success": (sum(r["unit_fixed"] for r in runs) / unit_total) if unit_total else None,
            "unit_back_s": _median([x for r in runs for x in r["unit_back_s"]]),
            "tried": sum(r["tried"] for r in runs),
            "to_gs": sum(r["to_gs"] for r in runs),
            "messages_per_repair": _median(r["messages_per_repair"] for r in runs),
            "all_up": all(r["success"] for r in runs),
        }
    a, b = out["repair"]["valid_fraction"], out["no repair"]["valid_fraction"]
    ratio = a / b if a is not None and b else None

    def cell(v, fmt="{:.3g}"):
        return "-" if v is None else fmt.format(v)

    print(f"\n  {'configuration':<12} {'valid':>7} {'agree':>7} {'detect s':>9} {'repair s':>9} {'success':>8} "
          f"{'per unit':>9} {'back s':>7} {'tried':>6} {'to GS':>6} {'msg/repair':>11}")
    for name, r in out.items():
        print(f"  {name:<12} {cell(r['valid_fraction'], '{:.1%}'):>7} {cell(r['agreement'], '{:.1%}'):>7} "
              f"{cell(r['detection_s']):>9} {cell(r['repair_s']):>9} {cell(r['repair_success'], '{:.0%}'):>8} "
              f"{cell(r['unit_success'], '{:.0%}'):>9} {cell(r['unit_back_s']):>7} "
              f"{r['tried']:>6} {r['to_gs']:>6} {cell(r['messages_per_repair'], '{:.0f}'):>11}")
    print(f"\n  valid-time ratio, repair / no repair: {cell(ratio, '{:.2f}')}   (target: repair success >= 90 %; "
          "success: per network episode, per unit: per unit outage, back s: median time a unit was out)")
    result = {"duration_s": duration, "seeds": seeds, "speedup": speedup, "load": os.getloadavg()[0],
              "configurations": out, "valid_ratio": ratio}
    if emit_json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="120 s simulated, one seed")
    parser.add_argument("--json", action="store_true", help="print the table as JSON too")
    args = parser.parse_args()
    main(args.quick, args.json)
