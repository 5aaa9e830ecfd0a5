"""Whole-mission figures (issue 19): the policies side by side with the bound, and a lossy radio.

    python benchmarks/bench_mission.py                # urban, 4 rovers, 8 nomadic units, 600 s, 5 seeds
    python benchmarks/bench_mission.py --quick        # the default mission (4 units, 120 s), 2 seeds
    python benchmarks/bench_mission.py --workers 2    # missions at once (default 1: a quiet machine's figures)
    python benchmarks/bench_mission.py --json         # the figures as one JSON line too

A campaign (`sim.mission.campaign.run_campaign`, every mission's members real processes) of
the same seeds under each policy — `none` (nobody repairs), `local` (the rovers' auction,
the ground station when none can help), `proactive` (the auction that also moves before a unit
leaves sight: the default), `central` (the ground station re-places the whole fleet whenever
the network is invalid) — and `local` over XBee only with 20 % of the radio
transmissions lost. Per configuration the campaign's table: valid fraction (mean, worst),
the estimated bound (Algorithm 6 placing at the units' true positions every simulated
second), restore time (median, p95), unit outage success, repairs that restored their unit's
sight over drives, messages per repair. Headlines: `local` and `proactive` against `none` (mean
difference and the worst seed's difference) and each as a share of the bound. These are figures of a
simulation on a shared machine, so the load is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sim.mission.campaign import aggregate, run_campaign, table  # noqa: E402
from sim.mission.spec import MissionSpec  # noqa: E402


def main(quick: bool = False, emit_json: bool = False, workers: int = 1) -> dict:
    seeds = [1, 2] if quick else [1, 2, 3, 4, 5]
    base = (MissionSpec() if quick else
            MissionSpec(duration_s=600.0, speedup=10.0, units=8, vehicles=4, mobility="nomadic", range_m=60.0))
    print(f"mission figures: {base.world}, {base.vehicles} rovers, {base.units} {base.mobility} units, "
          f"{base.duration_s:g} s simulated at {base.speedup:g}x, seeds {seeds}, {workers} worker(s); "
          f"load {os.getloadavg()[0]:.2f}", flush=True)

    def progress(done, total, m):
        what = m.error or f"valid {m.valid_fraction:.3f}, bound {m.bound if m.bound is None else round(m.bound, 3)}"
        print(f"  [{done}/{total}] seed {m.seed}, {m.policy}: {what}, {m.wall_s:.0f} s wall", flush=True)

    policies = ["none", "local", "proactive", "central"]
    missions = run_campaign([replace(base, seed=s, policy=p) for s in seeds for p in policies], workers=workers,
                            progress=progress)
    figures = aggregate(missions, policies)
    radio = run_campaign([replace(base, seed=s, policy="local", transport="xbee", loss=0.2) for s in seeds],
                         workers=workers, progress=progress)
    figures["local, xbee 20 %"] = aggregate(radio, ["local"])["local"]
    print()
    print(table(figures, seeds))
    by = {(m.seed, m.policy): m.valid_fraction for m in missions if m.error is None}
    headline = {}
    for policy in ("local", "proactive"):  # the auction, and the default (the auction that also looks ahead)
        diffs = [by[(s, policy)] - by[(s, "none")] for s in seeds if (s, policy) in by and (s, "none") in by]
        bound, mean = figures[policy]["bound_mean"], figures[policy]["valid_mean"]
        headline[policy] = {"minus_none_mean": float(np.mean(diffs)) if diffs else None,
                            "minus_none_worst": min(diffs) if diffs else None,
                            "share_of_bound": mean / bound if bound and mean is not None else None}
        h = headline[policy]
        print(f"  {policy} - none: mean {h['minus_none_mean']}, worst seed {h['minus_none_worst']}; "
              f"{policy} / bound: {h['share_of_bound']}")
    print("  (targets: mean >= +0.15, never below -0.02, >= 0.85 of the bound)")
    result = {"duration_s": base.duration_s, "seeds": seeds, "speedup": base.speedup, "load": os.getloadavg()[0],
              "configurations": figures, "headline": headline}
    if emit_json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the default mission, two seeds")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON too")
    parser.add_argument("--workers", type=int, default=1, help="missions at once")
    args = parser.parse_args()
    main(args.quick, args.json, args.workers)
