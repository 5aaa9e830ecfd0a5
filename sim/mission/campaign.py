"""`sightlink-sim campaign`: many independent missions, in parallel, judged side by side.

    sightlink-sim campaign --seeds 1-4 --policy none,local,central [--mobility nomadic]
        [--sensing geometry] [--workers 2] [--scheduler tcp://HOST:8786] [--json]

Every (seed, policy) pair is one `sightlink-sim mission` (`run_mission`, every member a
process of its own), run in a local process pool of `--workers` processes or, with
`--scheduler`, as tasks of a dask.distributed cluster (each worker runs whole missions: give
it one thread per mission it may run at once). The same seed gives every policy the same
units' motion and the same start, so the policies are compared on the same missions.

Per policy the table gives the mean and the worst valid fraction (ground truth), the mean
bound (Algorithm 6 placing at the units' true positions at every judged instant: an estimate
of the best possible), the restore time (median and p95 over every disconnection that ended),
the per-unit outage success (the share of the times a unit left every vehicle's sight that
ended before the mission did), repairs that restored their unit's sight over drives, messages
per repair drive, and whether every daemon stayed up. A progress line goes to stderr as each
mission ends. O(seeds × policies) missions; a mission that cannot run is reported, not fatal.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from planning.errors import SightlinkError
from sim.mission.spec import DEFAULT, POLICIES, SENSINGS, TRANSPORTS, MissionSpec


@dataclass(frozen=True)
class MissionSummary:
    """What a campaign keeps of one mission (plain values: it crosses process boundaries)."""

    seed: int
    policy: str
    valid_fraction: float | None = None
    bound: float | None = None
    restore_s: tuple[float, ...] = ()
    unit_outages: int = 0
    unit_outages_ended: int = 0
    drives: int = 0
    repairs_succeeded: int = 0
    messages: int = 0
    daemons_ok: bool = False
    wall_s: float = 0.0
    error: str | None = None
    #: share of the instants at which the fleet's published validity equals the truth
    agreement: float | None = None
    #: rover-instants that said valid after the truth had been invalid for over 2 s, of those judged
    stale_valid: int = 0
    judged: int = 0
    #: outages still open at the end that began less than the restore target (15 s) before it
    unit_outages_young: int = 0
    #: what went wrong with the daemons (which exited how, the end of its log), as the report says
    problems: tuple[str, ...] = ()


def run_one(spec: MissionSpec, keep: str | None = None) -> MissionSummary:
    """One mission, summarised; a mission that cannot run comes back with its `error`. With
    `keep`, every process's configuration and log go to `keep/seed<S>-<policy>` (on the machine
    that runs the mission)."""
    from sim.mission.run import run_mission

    t0 = time.monotonic()
    where = os.path.join(keep, f"seed{spec.seed}-{spec.policy}") if keep else None
    try:
        r = run_mission(spec, keep=where)
    except SightlinkError as exc:
        return MissionSummary(spec.seed, spec.policy, wall_s=time.monotonic() - t0, error=str(exc))
    restore = tuple(float(e["end"] - e["start"]) for e in r.episodes if e["end"] is not None)
    return MissionSummary(
        spec.seed, spec.policy, r.valid_fraction, r.bound, restore, r.unit_outages["count"],
        r.unit_outages["ended"], r.repairs["drives"], r.repairs["succeeded"],
        sum(m["count"] for m in r.messages.values()), r.daemons_ok, r.wall_s, problems=tuple(r.problems),
        agreement=r.protocol_agreement, stale_valid=r.stale_valid["instants"], judged=r.stale_valid["judged"],
        unit_outages_young=r.unit_outages.get("young", 0))


def parse_seeds(text: str) -> list[int]:
    """"A-B" (inclusive), "A,B,C", or one seed; at most 10,000."""
    out: list[int] = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if sep else int(a)
        except ValueError:
            raise SightlinkError(f"--seeds: expected A-B, A,B,C or N, got {text!r}") from None
        if hi < lo:
            raise SightlinkError(f"--seeds: {part.strip()!r} runs backwards")
        out.extend(range(lo, hi + 1))
        if len(out) > 10_000:
            raise SightlinkError("--seeds: at most 10000 seeds")
    return sorted(set(out))


def parse_policies(text: str) -> list[str]:
    out = [p.strip() for p in text.split(",") if p.strip()]
    bad = [p for p in out if p not in POLICIES]
    if bad or not out:
        raise SightlinkError(f"--policy: expected a list of {', '.join(POLICIES)}, got {text!r}")
    return list(dict.fromkeys(out))


def _stats(x: Sequence[float]) -> tuple[float | None, float | None]:
    if not len(x):
        return None, None
    return float(np.median(x)), float(np.percentile(x, 95))


def aggregate(missions: Iterable[MissionSummary], policies: Sequence[str]) -> dict[str, dict]:
    """Per policy: the campaign's figures over the missions that ran (see the module docstring)."""
    rows = list(missions)
    out = {}
    for policy in policies:
        ran = [m for m in rows if m.policy == policy and m.error is None]
        valid = [m.valid_fraction for m in ran]
        bounds = [m.bound for m in ran if m.bound is not None]
        restore = [s for m in ran for s in m.restore_s]
        outages = sum(m.unit_outages for m in ran)
        drives = sum(m.drives for m in ran)
        median, p95 = _stats(restore)
        agree = [m.agreement for m in ran if m.agreement is not None]
        out[policy] = {
            "missions": len(ran), "failed_to_run": sum(1 for m in rows if m.policy == policy and m.error),
            "valid_mean": float(np.mean(valid)) if valid else None, "valid_worst": min(valid) if valid else None,
            "bound_mean": float(np.mean(bounds)) if bounds else None,
            "restore_s": {"median": median, "p95": p95, "count": len(restore)},
            "unit_outage_success": sum(m.unit_outages_ended for m in ran) / outages if outages else None,
            "unit_outages": outages,
            # the same without the outages too young to judge (begun in a mission's last 15 s, still open)
            "unit_outage_success_judged": (sum(m.unit_outages_ended for m in ran) / judged_outages
                                           if (judged_outages := outages - sum(m.unit_outages_young for m in ran))
                                           else None),
            "drives": drives, "repairs_succeeded": sum(m.repairs_succeeded for m in ran),
            "messages_per_repair": sum(m.messages for m in ran) / drives if drives else None,
            "daemons_ok": all(m.daemons_ok for m in ran),
            "agreement_mean": float(np.mean(agree)) if agree else None,
            "stale_valid": sum(m.stale_valid for m in ran), "judged": sum(m.judged for m in ran),
        }
    return out


def _cell(v, fmt: str = "{:.2f}") -> str:
    return "-" if v is None else fmt.format(v)


def table(figures: dict[str, dict], seeds: Sequence[int]) -> str:
    lines = [f"campaign: {len(seeds)} seeds ({seeds[0]}..{seeds[-1]}) per policy; valid = share of the time the "
             "true network was valid; bound = Algorithm 6 placing at every instant (an estimate)",
             f"  {'policy':<8} {'runs':>4} {'valid mean':>10} {'worst':>6} {'bound':>6} {'restore s':>9} "
             f"{'p95':>6} {'unit back':>9} {'repaired/drives':>15} {'msg/repair':>10} {'agrees':>7} {'late valid':>10} "
             f"{'daemons':>8}"]
    for policy, f in figures.items():
        r = f["restore_s"]
        lines.append(
            f"  {policy:<8} {f['missions']:>4} {_cell(f['valid_mean'], '{:.3f}'):>10} "
            f"{_cell(f['valid_worst'], '{:.3f}'):>6} {_cell(f['bound_mean'], '{:.3f}'):>6} "
            f"{_cell(r['median'], '{:.1f}'):>9} {_cell(r['p95'], '{:.1f}'):>6} "
            f"{_cell(f['unit_outage_success'], '{:.0%}'):>9} {f['repairs_succeeded']:>7}/{f['drives']:<7} "
            f"{_cell(f['messages_per_repair'], '{:.0f}'):>10} {_cell(f['agreement_mean'], '{:.1%}'):>7} "
            f"{f['stale_valid']:>10} {'all up' if f['daemons_ok'] else 'FAILED':>8}"
            + (f"  ({f['failed_to_run']} did not run)" if f["failed_to_run"] else ""))
    return "\n".join(lines)


def run_campaign(specs: Sequence[MissionSpec], *, workers: int = 1, scheduler: str | None = None,
                 progress: Callable[[int, int, MissionSummary], None] = lambda done, total, m: None,
                 keep: str | None = None) -> list[MissionSummary]:
    """Run every spec once: in a process pool of `workers`, or on the dask cluster at `scheduler`;
    `keep`: a folder for every mission's configurations and logs (`run_one`)."""
    out: list[MissionSummary] = []
    if scheduler:
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise SightlinkError("--scheduler needs dask.distributed (pip install 'sightlink[cluster]')") from None
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise SightlinkError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
        with client:
            futures = client.map(run_one, list(specs), pure=False, keep=keep)
            for future in as_completed(futures):
                out.append(future.result())
                progress(len(out), len(specs), out[-1])
        return out
    if workers <= 1:
        for spec in specs:
            out.append(run_one(spec, keep))
            progress(len(out), len(specs), out[-1])
        return out
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed as done_first

    # spawned, not forked: a mission's process runs threads (Zenoh, asyncio) of its own
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for future in done_first([pool.submit(run_one, s, keep) for s in specs]):
            out.append(future.result())
            progress(len(out), len(specs), out[-1])
    return out


def register(sub) -> None:
    from groundstation.args import positive

    p = sub.add_parser("campaign", help="many missions in parallel: the policies side by side with the bound",
                       description="Run one mission per seed and policy (locally in a process pool, or on a "
                                   "dask.distributed cluster) and print, per policy, the valid fraction (mean, "
                                   "worst), the bound, restore times, unit outage success and messages per repair.")
    p.add_argument("--seeds", default="1-4", help="A-B, A,B,C or N (default 1-4)")
    p.add_argument("--policy", default=",".join(POLICIES), help=f"comma-separated: {','.join(POLICIES)} (default all)")
    p.add_argument("--world", default=DEFAULT["world"])
    p.add_argument("--duration", type=positive, default=DEFAULT["duration"], metavar="S")
    p.add_argument("--speedup", type=positive, default=DEFAULT["speedup"])
    p.add_argument("--vehicles", type=int, default=DEFAULT["vehicles"])
    p.add_argument("--units", type=int, default=DEFAULT["units"])
    p.add_argument("--mobility", default=DEFAULT["mobility"], help="random_waypoint, nomadic or a BonnMotion FILE.movements.gz (or .movements)")
    p.add_argument("--sensing", choices=SENSINGS, default=DEFAULT["sensing"])
    p.add_argument("--cameras", type=int, default=1,
                   help="cameras per rover with --sensing camera, spread evenly from the heading (default 1)")
    p.add_argument("--transport", choices=TRANSPORTS, default=DEFAULT["transport"])
    p.add_argument("--loss", type=float, default=DEFAULT["loss"])
    p.add_argument("--range", type=float, default=DEFAULT["range"], metavar="M", help="0 = unlimited")
    p.add_argument("--workers", type=int, default=1, help="missions at once in the local pool (default 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="dask.distributed scheduler, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--json", action="store_true", help="print the figures and every mission as JSON")
    p.add_argument("--keep", metavar="DIR", help="copy every mission's configurations and logs to DIR/seed<S>-<policy>")
    p.set_defaults(handler=_run)


def specs_for(args: argparse.Namespace, seeds: Sequence[int], policies: Sequence[str]) -> list[MissionSpec]:
    if not math.isfinite(args.range) or args.range < 0:
        raise SightlinkError("--range must be >= 0 (0 = unlimited)")
    base = MissionSpec(world=args.world, duration_s=args.duration, speedup=args.speedup, vehicles=args.vehicles,
                       units=args.units, mobility=args.mobility, transport=args.transport, sensing=args.sensing,
                       loss=args.loss, range_m=None if args.range == 0 else args.range, cameras=args.cameras)
    from planning.loaders import load_world

    load_world(base.world)  # a bad world is one message now, not one per mission
    return [replace(base, seed=s, policy=p) for s in seeds for p in policies]


def _run(args: argparse.Namespace) -> int:
    seeds, policies = parse_seeds(args.seeds), parse_policies(args.policy)
    if not 1 <= args.workers <= 64:
        raise SightlinkError("--workers must be in 1..64")
    specs = specs_for(args, seeds, policies)
    t0 = time.monotonic()

    def progress(done: int, total: int, m: MissionSummary) -> None:
        what = f"error: {m.error}" if m.error else f"valid {m.valid_fraction:.3f}, bound {_cell(m.bound, '{:.3f}')}"
        if m.problems:  # the first line of each: which daemon exited how
            what += "; daemons: " + "; ".join(p.splitlines()[0] for p in m.problems)
        print(f"  [{done}/{total}] seed {m.seed}, {m.policy}: {what} ({time.monotonic() - t0:.0f} s)",
              file=sys.stderr, flush=True)

    print(f"campaign: {len(specs)} missions ({len(seeds)} seeds x {', '.join(policies)}) on "
          f"{args.scheduler or f'{args.workers} local worker(s)'}; load {os.getloadavg()[0]:.2f}",
          file=sys.stderr, flush=True)
    missions = run_campaign(specs, workers=args.workers, scheduler=args.scheduler, progress=progress,
                            keep=args.keep)
    missions.sort(key=lambda m: (m.seed, policies.index(m.policy)))
    figures = aggregate(missions, policies)
    if args.json:
        print(json.dumps({"seeds": seeds, "policies": figures, "missions": [asdict(m) for m in missions]}))
    else:
        print(table(figures, seeds))
    return 0 if all(m.error is None and m.daemons_ok for m in missions) else 1
