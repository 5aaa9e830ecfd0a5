"""Construction safety planning (ch. 4): seconds per plan, parallel speed-up, peak memory.

1. The site of Fig. 4.1 (built-in ``two_buildings``): all plans and variants, seconds per
   simulated plan, against a reference run in the same process that shares nothing between
   plans (a fresh memo per plan) — the ratio is what sharing the paths, roadmaps and queue
   simulations across plans buys.
2. A 10-activity graph (three chains of 4, 4 and 2 activities: 10!/(4!·4!·2!) = 3150 orders)
   with a limit of 1000 plans cut into the same 8 tasks, run in this process, on 2 local
   processes and on a 2-worker dask.distributed LocalCluster on loopback (both started
   before the clock); the speed-up is the 1-process time over the others, and the tables
   must be equal.
3. Peak resident memory of this process and of its children (ru_maxrss).

    python benchmarks/bench_safety.py [--quick]
"""

from __future__ import annotations

import resource
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from importlib.resources import files

from planning.safety import count_orders, make_plans, parse_scenario, run_plans, variants_of
from planning.safety.run import Task, evaluate

try:
    from common import row
except ImportError:  # run from the repository root
    sys.path.insert(0, "benchmarks")
    from common import row


TASKS = 8


def builtin(name: str):
    with open(str(files("planning.safety") / "data" / f"{name}.toml"), "rb") as fh:
        return parse_scenario(tomllib.load(fh))


def ten_activities():
    """Three chains of trucks on their own lanes of a 100 m x 60 m site."""
    acts = []
    chains = (("a", 4, 10.0), ("b", 4, 30.0), ("c", 2, 50.0))
    for prefix, n, y in chains:
        for k in range(n):
            acts.append({"name": f"{prefix}{k + 1}", "parents": [f"{prefix}{k}"] if k else [], "amount": 20.0,
                         "equipment": [{"type": "truck", "speed": 4.0, "capacity": 10.0, "load_time": 5.0,
                                        "dump_time": 5.0, "load": [20.0 + 4 * k, y], "dump": [80.0 - 4 * k, y]}]})
    return parse_scenario({"name": "ten", "site": {"boundary": [[0, 0], [100, 0], [100, 60], [0, 60]]},
                           "activities": acts, "safety": {"grid": 2.0, "beta": 2.0, "max_time": 3600.0}})


def pool_submit(workers: int):
    pool = ProcessPoolExecutor(max_workers=workers)

    def submit(fn, tasks):
        for fut in as_completed([pool.submit(fn, t) for t in tasks]):
            yield fut.result()

    return submit, pool


def table(results):
    return [(r.name, r.feasible, r.cost, r.risk, r.duration) for r in results]


def main(quick: bool = False) -> None:
    print(f"  load: {open('/proc/loadavg').read().split()[:3]}")
    # 1. Fig. 4.1 site, all plans and variants
    sc = builtin("two_buildings")
    plans = list(make_plans(sc.graph))
    kinds = variants_of(sc, True)
    t0 = time.perf_counter()
    shared = run_plans(sc, plans, kinds)
    t_shared = time.perf_counter() - t0
    n = len(shared)
    t0 = time.perf_counter()
    for p in plans if not quick else plans[:2]:
        evaluate(Task(sc, (p,), kinds))  # each plan alone: nothing shared
    t_alone = (time.perf_counter() - t0) / ((len(plans) if not quick else 2) * len(kinds))
    print(f"  Fig. 4.1 site: {len(plans)} plans x {len(kinds)} variants = {n} simulations, "
          f"{sum(r.feasible for r in shared)} feasible")
    row("seconds per simulated plan (shared memo)", t_shared / n, "s", reference=t_alone)

    # 2. ten activities, >= 1000 orders
    ten = ten_activities()
    total = count_orders(ten.graph)
    limit = 100 if quick else 1000
    plans = list(make_plans(ten.graph, limit))
    print(f"  10-activity graph: {total} orders, {len(plans)} simulated")
    # the same cut into tasks everywhere (each task memoises alone), so only the workers differ
    t0 = time.perf_counter()
    one = run_plans(ten, plans, ("original",), tasks=TASKS, detail=False)
    t1 = time.perf_counter() - t0
    row("1 process, seconds per plan", t1 / len(plans), "s")
    submit, pool = pool_submit(2)
    try:
        list(pool.map(abs, [1, 2]))  # workers up before the clock starts, as the dask cluster is
        t0 = time.perf_counter()
        two = run_plans(ten, plans, ("original",), submit=submit, tasks=TASKS, detail=False)
        t2 = time.perf_counter() - t0
    finally:
        pool.shutdown()
    row("2 local processes, seconds per plan", t2 / len(plans), "s", reference=t1 / len(plans))
    from distributed import Client, LocalCluster
    from distributed import as_completed as dask_completed

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster, Client(cluster) as client:
        def dsubmit(fn, tasks):
            for fut in dask_completed(client.map(fn, tasks, pure=False)):
                yield fut.result()

        t0 = time.perf_counter()
        three = run_plans(ten, plans, ("original",), submit=dsubmit, tasks=TASKS, detail=False)
        t3 = time.perf_counter() - t0
    row("2-worker dask cluster, seconds per plan", t3 / len(plans), "s", reference=t1 / len(plans))
    print(f"  tables equal: {table(one) == table(two) == table(three)}")

    # 3. memory
    me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    row("peak resident memory, this process", me, "MB")
    row("peak resident memory, largest child", kids, "MB")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
