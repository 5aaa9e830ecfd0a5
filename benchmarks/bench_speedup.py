"""One mission at several speed-ups (issue 19, item 3): does the fleet keep up in simulated time?

    python benchmarks/bench_speedup.py                         # seeds 1 2, at 1x 4x 10x, 60 s
    python benchmarks/bench_speedup.py --seeds 1 --speedups 1 10 --duration 120 [--no-repair]

Every daemon reads the simulation's time (`comms.clock`), so with enough CPU one seed gives
the same outcome at every speed-up. Per run (`sim.mission.run_mission`, every member a
process) it prints, in simulated seconds: the valid fraction, the fleet's agreement with the
truth, the median detection delay, validity reports per rover and simulated second (the
configured rate is one round a second plus one per change), the median round duration, and
for the auctions the share of events whose every live rover's bid arrived and the events
handed to the ground station. Wall figures are the machine's, not the fleet's: the load is
printed with each run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sim.mission import MissionSpec, run_mission  # noqa: E402


def measure(seed: int, speedup: float, duration: float, repair: bool) -> dict:
    load = os.getloadavg()[0]
    spec = MissionSpec(seed=seed, speedup=speedup, duration_s=duration, policy="local" if repair else "none")
    r = run_mission(spec)
    reports = [(t, who, m) for t, who, m in r.records.reports if 0 <= t <= duration]
    rovers = {who for _, who, _ in reports} or {0}
    events = [d for _, _, d in r.records.repairs if d.get("kind") in ("awarded", "unconfirmed", "ground_station")]
    full = [d for d in events if len(d.get("bids") or {}) >= spec.vehicles - 1]
    return {"seed": seed, "speedup": speedup, "load": round(load, 1), "wall_s": round(r.wall_s, 1),
            "valid": round(r.valid_fraction, 3),
            "agreement": None if r.protocol_agreement is None else round(r.protocol_agreement, 3),
            "detection_s": r.detection_delay_s["median"],
            "reports_per_rover_s": round(len(reports) / len(rovers) / duration, 2),
            "round_ms": float(np.median([m.duration_ms for _, _, m in reports])) if reports else None,
            "events": len(events), "bids_all_in": len(full), "to_gs": r.repairs["to_ground_station"],
            "tried": r.repairs["tried"], "ok": r.daemons_ok}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    p.add_argument("--speedups", type=float, nargs="+", default=[1.0, 4.0, 10.0])
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--no-repair", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows = []
    for seed in args.seeds:
        for k in args.speedups:
            row = measure(seed, k, args.duration, not args.no_repair)
            rows.append(row)
            print(json.dumps(row) if args.json else
                  "seed {seed} at {speedup:g}x (load {load}): valid {valid}, agreement {agreement}, detection "
                  "{detection_s} s, {reports_per_rover_s} reports/rover/s, round {round_ms} ms, events {events} "
                  "(all bids in {bids_all_in}, to GS {to_gs}), tried {tried}, wall {wall_s} s".format(**row),
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
