"""The distributed validity protocol (Alg. 4): round time, messages and bytes over XBee.

Ten vehicles and ten units on the built-in urban world (a 60 m line-of-sight range), in
states grown as relay networks (about half of them then broken by one stray unit), rounds run by `sim.validity_net` over one 250 kbit/s DigiMesh channel with
2-10 ms of latency per hop, with no loss and with 20 % / 30 % of frames lost. Figures are
simulated time (the radio's), except the last rows: the wall-clock cost of the state
machine itself, against the centralised check (Alg. 3) on the same states as the reference
(ratio = reference time / ours, per round).
"""

from __future__ import annotations

import random
import statistics
import time

import numpy as np

from common import row
from comms.protocol import Roster
from planning.network import check_network
from planning.visibility import visible
from planning.loaders import load_world
from sim.validity_net import run_round


def states(count: int, n: int = 10, m: int = 10, seed: int = 0):
    """Fleets grown as a relay network (each vehicle placed in sight of an earlier one, each
    unit in sight of a vehicle); in every other state one unit is then moved anywhere, which
    usually breaks it. So about half the states are valid, as in a mission."""
    world = load_world("urban")
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = world.bounds

    def free(k: int) -> np.ndarray:
        pts = rng.uniform([x0, y0], [x1, y1], size=(8 * k + 8, 2))
        return pts[world.contains(pts)][:k]

    def near(anchors: np.ndarray) -> np.ndarray:
        while True:
            a = anchors[rng.integers(len(anchors))]
            p = a + rng.uniform(-55, 55, size=2)
            if world.contains(p[None])[0] and visible(world, a[None], p[None], sight_range=60.0)[0, 0]:
                return p

    out = []
    while len(out) < count:
        vehicles = free(1)
        while len(vehicles) < n:
            vehicles = np.vstack([vehicles, near(vehicles)])
        units = np.array([near(vehicles) for _ in range(m)])
        if len(out) % 2:
            units[rng.integers(m)] = free(1)[0]
        check = check_network(world, vehicles, units, sight_range=60.0)
        vids, uids = tuple(range(1, n + 1)), tuple(range(100, 100 + m))
        views = {vids[i]: ({vids[j] for j in range(n) if check.relay[i, j]},
                           {uids[k] for k in range(m) if check.coverage[i, k]}) for i in range(n)}
        out.append((Roster(vids, uids), views, check, (world, vehicles, units)))
    return out


def main(quick: bool = False) -> None:
    cases = states(40 if quick else 200)
    print(f"  {len(cases)} states, 10 vehicles + 10 units, urban, range 60 m; "
          f"{sum(c[2].valid for c in cases)} valid")
    for loss in (0.0, 0.2, 0.3):
        times, msgs, sent, per_edge, right = [], [], [], [], 0
        for k, (roster, views, check, _) in enumerate(cases):
            r = run_round(views, roster, roster.vehicles[k % 10], loss=loss, bitrate=250_000,
                          rng=random.Random(k))
            times.append(r.duration_s)
            msgs.append(r.messages)
            sent.append(r.bytes_sent)
            edges = int(check.relay.sum()) // 2
            if edges:
                per_edge.append(r.messages / edges)
            right += r.decision is not None and r.decision.valid == check.valid
        q = statistics.quantiles(times, n=20)
        row(f"round time, loss {loss:.0%} (median)", statistics.median(times) * 1000, "ms")
        row(f"round time, loss {loss:.0%} (p95)", q[-1] * 1000, "ms")
        row(f"messages per round, loss {loss:.0%} (median)", statistics.median(msgs), "msgs")
        row(f"messages per relay edge, loss {loss:.0%} (max)", max(per_edge), "msgs", target="<= 2 at 0 %")
        row(f"bytes per round, loss {loss:.0%} (median)", statistics.median(sent), "B")
        row(f"right answers, loss {loss:.0%}", 100 * right / len(cases), "%")
    # CPU: the state machines of one round against Alg. 3 on the same geometry
    ours, ref = [], []
    for k, (roster, views, _, (world, vehicles, units)) in enumerate(cases):
        t0 = time.perf_counter()
        run_round(views, roster, roster.vehicles[0], rng=random.Random(k))
        ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        check_network(world, vehicles, units, sight_range=60.0)
        ref.append(time.perf_counter() - t0)
    row("CPU per round, all ten state machines (median)", statistics.median(ours) * 1000, "ms",
        reference=statistics.median(ref) * 1000)


if __name__ == "__main__":
    main()
