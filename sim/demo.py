"""`sightlink-sim demo`: a simulated relay mission, from the ground station's plan to the wheels.

On a world with a geographic origin, the ground station

1. computes the optimal relay chain from the operator to a unit (the communication map of
   `planning.relaymap`, line-of-sight link model with a range);
2. starts, per relay, a MAVLink rover simulator (`sightlink-sim vehicle`) and a rover daemon
   (`sightlink-rover`) as separate processes, joined over Zenoh on loopback;
3. plans each relay's drive from where it is parked to its chain position (shortest path
   with clearance through the visibility graph), sends it as a signed relocation order,
   and follows the vehicles' states while they drive (sped up);
4. reports each relay's final position, the chain's link costs as planned and as reached,
   whether every link holds (line of sight within range at the final positions), and the time
   taken; and draws the trajectories.

Exit status 0 when every relay arrived and every link holds, 1 otherwise, 2 for bad input.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from groundstation.args import count, point, positive
from planning.errors import SightlinkError
from planning.linkmodel import LinkModel, link_costs
from planning.loaders import load_world
from planning.relaymap import relay_chain
from planning.shortest_path import VisibilityGraphPlanner
from planning.visibility import visible_pairs
from planning.world import World, inflate, require_free
from sim.processes import Processes, free_port

log = logging.getLogger(__name__)

#: built-in scenario: a unit deep in the urban block, three relays parked by the operator
DEFAULT = dict(world="urban", operator=(8.0, 8.0), unit=(140.0, 120.0), relays=3, grid=6.0, range=60.0,
               parked=((4.0, 12.0), (9.0, 12.0), (12.0, 4.0)))
FLEET = "demo"
#: most relays a demo runs (`--relays`)
MAX_RELAYS = 32
CLEARANCE = 1.0  # metres kept between a driving rover and the obstacles
MARGIN = 1.5  # metres a relay may stop from its chain position without breaking a link


@dataclass(frozen=True)
class RelayReport:
    vehicle_id: int
    start: tuple[float, float]
    target: tuple[float, float]
    final: tuple[float, float] | None
    error_m: float | None
    status: str
    path_length_m: float
    elapsed_s: float


@dataclass(frozen=True)
class DemoReport:
    world: str
    operator: tuple[float, float]
    unit: tuple[float, float]
    relays: list[RelayReport]
    planned_link_costs: list[float]
    link_costs: list[float]
    links_hold: list[bool]
    all_arrived: bool
    success: bool
    chain_cost_planned: float
    chain_cost: float
    time_s: float
    plan_s: float
    drive_s: float
    speedup: float
    picture: str | None = None
    trajectories: dict = field(default_factory=dict, repr=False)

    def to_json(self) -> dict:
        out = asdict(self)
        out.pop("trajectories")
        return json.loads(json.dumps(out, default=float, allow_nan=True).replace("Infinity", "null"))


def _within(kind, most: float):
    """An argparse type: `kind`, and at most `most`."""
    import argparse

    def parse(text: str) -> float:
        value = kind(text)
        if value > most:
            raise argparse.ArgumentTypeError(f"must be at most {most:g}, got {text}")
        return value

    return parse


def register(sub) -> None:
    p = sub.add_parser("demo", help="a simulated relay mission, end to end",
                       description="Plan a relay chain, start one simulated rover and one rover daemon "
                                   "per relay, send them signed orders and report whether the chain holds.")
    p.add_argument("--world", default=DEFAULT["world"], help="a world with an origin (default: urban)")
    p.add_argument("--operator", type=point, default=DEFAULT["operator"], metavar="X,Y")
    p.add_argument("--unit", type=point, default=DEFAULT["unit"], metavar="X,Y")
    p.add_argument("--relays", type=count(1, MAX_RELAYS), default=DEFAULT["relays"],
                   help=f"relays available (default 3, at most {MAX_RELAYS})")
    p.add_argument("--parked", type=point, action="append", metavar="X,Y",
                   help="where each relay starts (repeat; default: beside the operator)")
    p.add_argument("--grid", type=positive, default=DEFAULT["grid"], metavar="STEP", help="grid step, m")
    p.add_argument("--range", type=positive, default=DEFAULT["range"], metavar="R", help="radio range, m")
    p.add_argument("--speedup", type=_within(positive, 100.0), default=8.0,
                   help="simulated seconds per second (default 8, at most 100)")
    p.add_argument("--timeout", type=_within(positive, 86_400.0), default=120.0,
                   help="seconds to wait for arrival (at most a day)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plot", metavar="FILE.png", default="demo.png", help="trajectory picture (default demo.png)")
    p.set_defaults(handler=_run)


def _run(args) -> int:
    if args.range <= 2 * MARGIN:
        raise SightlinkError(f"--range must be more than {2 * MARGIN:g} m (links are planned {MARGIN:g} m short)")
    parked = args.parked or [p for p in DEFAULT["parked"]][: args.relays]
    if len(parked) < args.relays:
        raise SightlinkError(f"{args.relays} relays need {args.relays} --parked positions, got {len(parked)}")
    say = (lambda *a: None) if args.json else (lambda msg: print(msg, file=sys.stderr, flush=True))
    report = run_demo(args.world, args.operator, args.unit, args.relays, parked, grid=args.grid,
                      radio_range=args.range, speedup=args.speedup, timeout=args.timeout, plot=args.plot, say=say)
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        print(_table(report))
    return 0 if report.success else 1


def run_demo(world_spec: str, operator, unit, n_relays: int, parked, *, grid: float = 6.0, radio_range: float = 60.0,
             speedup: float = 8.0, timeout: float = 120.0, plot: str | None = None, say=lambda m: None) -> DemoReport:
    """Run the mission; see the module docstring. Raises SightlinkError for bad input."""
    t0 = time.monotonic()
    world = load_world(world_spec)
    if world.origin is None:
        raise SightlinkError(f"world '{world.name}' has no origin; the simulated autopilots need one")
    operator = tuple(float(v) for v in require_free(world, [operator], "operator")[0])
    unit = tuple(float(v) for v in require_free(world, [unit], "unit")[0])
    parked = require_free(world, parked[:n_relays], "parked relay")
    model = LinkModel("los", range=radio_range)
    # Plan in a world whose obstacles are grown by MARGIN and with the range cut by 2·MARGIN:
    # when every end of a link moves by less than MARGIN, every point of the link moves by
    # less than MARGIN, so a link planned there still holds where the relays really stop.
    robust = inflate(world, MARGIN)
    robust_model = LinkModel("los", range=radio_range - 2 * MARGIN)
    say(f"planning: communication map of '{world.name}' with grid {grid:g} m, up to {n_relays} relays, "
        f"links kept {MARGIN:g} m clear of obstacles")
    chain = relay_chain(robust, operator, unit, n_relays, robust_model, grid).chain
    if not chain.feasible:
        raise SightlinkError(f"{n_relays} relays cannot link the operator to the unit at {unit}")
    targets = np.asarray(chain.relays, float)
    k = len(targets)
    # the parked relays nearest their targets go; each drives along a shortest path with clearance
    cost = np.linalg.norm(parked[:, None, :] - targets[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(cost)
    assignment = {int(c): int(r) for r, c in zip(rows, cols)}  # chain slot -> parked index
    planner_world = inflate(world, CLEARANCE)
    planner = VisibilityGraphPlanner(planner_world)
    fallback = VisibilityGraphPlanner(world)
    paths = []
    import shapely

    for slot in range(k):
        start, goal = parked[assignment[slot]], targets[slot]
        # the planners aim at regions: a small disc, then the exact point as the last waypoint
        disc = shapely.Point(goal).buffer(0.05, quad_segs=4)
        path = None
        if planner_world.contains(np.vstack([start, goal])).all():
            path = planner(start, disc)
        if path is None:
            path = fallback(start, disc)
        if path is None:
            raise SightlinkError(f"no path from the relay parked at ({start[0]:g}, {start[1]:g}) to its chain "
                                 f"position ({goal[0]:g}, {goal[1]:g})")
        pts = np.asarray(path.path, float)
        pts[-1] = goal
        paths.append(pts)
    plan_s = time.monotonic() - t0
    say(f"planned in {plan_s:.1f} s: chain cost {chain.cost:.0f} through {k} relays; starting "
        f"{k} simulators and {k} rover daemons")

    with tempfile.TemporaryDirectory(prefix="sightlink-demo-") as tmp:
        fleet = _Fleet(Path(tmp), world_spec if not os.path.exists(world_spec) else os.path.abspath(world_spec),
                       world, speedup)
        try:
            for slot in range(k):
                fleet.start(slot + 1, paths[slot][0])
            t_drive = time.monotonic()
            outcomes, traj = asyncio.run(fleet.drive(paths, timeout, say))
            drive_s = time.monotonic() - t_drive
        finally:
            fleet.stop()

    relays, final = [], []
    for slot in range(k):
        out = outcomes[slot]
        st = out.state
        pos = (float(st.x), float(st.y)) if st is not None else None
        final.append(pos)
        err = float(np.hypot(pos[0] - targets[slot][0], pos[1] - targets[slot][1])) if pos else None
        length = float(np.sum(np.linalg.norm(np.diff(paths[slot], axis=0), axis=1)))
        relays.append(RelayReport(slot + 1, tuple(map(float, paths[slot][0])), tuple(map(float, targets[slot])),
                                  pos, err, out.status, length, float(out.elapsed_s)))
    arrived = all(r.status == "arrived" and r.final is not None for r in relays)
    nodes = np.array([operator, *[f if f is not None else (np.nan, np.nan) for f in final], unit], float)
    ok = np.isfinite(nodes).all(axis=1)
    a, b = nodes[:-1], nodes[1:]
    hold = np.zeros(len(a), bool)
    achieved = np.full(len(a), np.inf)
    valid = ok[:-1] & ok[1:]
    if valid.any():
        hold[valid] = visible_pairs(world, a[valid], b[valid], sight_range=radio_range)
        achieved[valid] = link_costs(world, model, a[valid], b[valid])
    picture = None
    if plot:
        picture = _draw(world, operator, unit, targets, paths, traj, nodes, hold, plot)
    return DemoReport(
        world=world.name, operator=operator, unit=unit, relays=relays,
        planned_link_costs=[float(c) for c in chain.link_costs], link_costs=[float(c) for c in achieved],
        links_hold=[bool(h) for h in hold], all_arrived=arrived, success=bool(arrived and hold.all()),
        chain_cost_planned=float(chain.cost), chain_cost=float(np.sum(achieved)),
        time_s=time.monotonic() - t0, plan_s=plan_s, drive_s=drive_s, speedup=speedup, picture=picture,
        trajectories=traj)


class _Fleet:
    """The processes of the mission: one simulator and one daemon per relay."""

    def __init__(self, tmp: Path, world_ref: str, world: World, speedup: float) -> None:
        self.tmp, self.world_ref, self.world, self.speedup = tmp, world_ref, world, speedup
        from comms.auth import Credentials, Role, issue, security_table
        from comms.fleet import GROUND_STATION_ID

        # every relay and the ground station sign as themselves (comms.auth)
        keys = tmp / "keys"
        issue(FLEET, {**{v: Role.ROVER for v in range(1, MAX_RELAYS + 1)}, GROUND_STATION_ID: Role.GROUND_STATION},
              keys)
        self.security = lambda v: security_table(keys, v, Role.ROVER)
        self.key = Credentials.from_files(GROUND_STATION_ID, **security_table(keys, GROUND_STATION_ID,
                                                                              Role.GROUND_STATION))
        self.gs_port = free_port()
        self.processes = Processes(tmp)

    def start(self, vehicle_id: int, start_xy: np.ndarray) -> None:
        from rover.config import config_text

        lat, lon = self.world.to_geo(start_xy[None, :])[0]
        sim = self.processes.spawn(f"sim{vehicle_id}", [
            "sim.cli", "vehicle", "--home", f"{lat:.9f},{lon:.9f},{self.world.origin.alt}",
            "--listen", "tcp:127.0.0.1:0", "--speedup", f"{self.speedup:g}", "--sysid", str(vehicle_id),
            # GUIDED stops within WP_RADIUS of each waypoint and the rover checks the next leg
            # from there: relay paths turn close to corners, so the relays use a tight radius
            "--wp-radius", "0.5"])
        line = sim.stdout.readline().strip()  # "listening tcp:127.0.0.1:PORT"
        if not line.startswith("listening"):
            raise SightlinkError(f"vehicle simulator {vehicle_id} did not start: {self.processes.log_tail(f'sim{vehicle_id}')}")
        address = line.split()[-1]
        cfg = self.tmp / f"rover{vehicle_id}.toml"
        cfg.write_text(config_text(vehicle_id, FLEET, self.world_ref, address, security=self.security(vehicle_id),
                                   connect=[f"tcp/127.0.0.1:{self.gs_port}"], state_rate_hz=5.0,
                                   arrival_tolerance_m=1.0))
        self.processes.spawn(f"rover{vehicle_id}", ["rover.daemon", "--config", str(cfg)])

    async def drive(self, paths: list[np.ndarray], timeout: float, say):
        from comms.fleet import fleet_client
        from comms.zenoh_transport import ZenohSettings

        settings = ZenohSettings(listen=(f"tcp/127.0.0.1:{self.gs_port}",))
        ids = list(range(1, len(paths) + 1))
        traj: dict[int, list[tuple[float, float]]] = {i: [] for i in ids}

        def on_state(st) -> None:
            if st.vehicle_id in traj:
                traj[st.vehicle_id].append((float(st.x), float(st.y)))

        async with fleet_client(FLEET, self.key, settings, connect_timeout=10.0) as client:
            watch = asyncio.create_task(client.collect_states(timeout + 60.0, on_state))
            deadline = time.monotonic() + 30.0
            while not all(traj[i] for i in ids):
                for name in self.processes.died():
                    raise SightlinkError(f"{name} exited early: {self.processes.log_tail(name)}")
                if time.monotonic() > deadline:
                    missing = [i for i in ids if not traj[i]]
                    raise SightlinkError(f"no state from vehicles {missing} within 30 s")
                await asyncio.sleep(0.1)
            say(f"fleet up: {len(ids)} vehicles report; sending signed relocation orders")
            outcomes = await asyncio.gather(*(
                client.send_order(i, [tuple(p) for p in paths[i - 1][1:]], expiry_s=60.0,
                                  arrive_timeout=timeout) for i in ids))
            for i, out in zip(ids, outcomes):
                say(f"  relay {i}: {out.status}" + (f" ({out.reason})" if out.reason else ""))
            watch.cancel()
            try:
                await watch
            except asyncio.CancelledError:
                pass
        return list(outcomes), traj

    def stop(self) -> None:
        self.processes.stop(("rover", "sim"))  # daemons first (they hold their vehicles)


def _draw(world, operator, unit, targets, paths, traj, nodes, hold, path) -> str:
    from groundstation import plot

    fig, ax = plot.figure(world, f"{world.name}: relay mission")
    colours = ["#e6550d", "#31a354", "#756bb1", "#3182bd", "#de2d26", "#636363"]
    for slot, pts in enumerate(paths):
        c = colours[slot % len(colours)]
        ax.plot(pts[:, 0], pts[:, 1], ls=":", c=c, lw=1, zorder=4)
        t = np.asarray(traj.get(slot + 1) or [], float).reshape(-1, 2)
        if len(t):
            ax.plot(t[:, 0], t[:, 1], c=c, lw=2, zorder=5, label=f"relay {slot + 1}")
    for (a, b), ok in zip(zip(nodes[:-1], nodes[1:]), hold):
        if np.isfinite(a).all() and np.isfinite(b).all():
            ax.plot([a[0], b[0]], [a[1], b[1]], c="#2ca02c" if ok else "#d62728", lw=1.5, ls="--", zorder=5)
    plot.points(ax, [operator], "operator")
    plot.points(ax, [unit], "unit")
    plot.points(ax, targets, "relay", label="chain positions")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=8)
    return plot.save(fig, path)


def _table(r: DemoReport) -> str:
    lines = [f"relay mission on '{r.world}': operator {r.operator} → unit {r.unit}, "
             f"{len(r.relays)} relays, speed-up {r.speedup:g}×"]
    for rel in r.relays:
        fin = f"({rel.final[0]:.1f}, {rel.final[1]:.1f})" if rel.final else "unknown"
        err = f"{rel.error_m:.2f} m off" if rel.error_m is not None else ""
        lines.append(f"  relay {rel.vehicle_id}: {rel.status:<8} at {fin} target ({rel.target[0]:.1f}, "
                     f"{rel.target[1]:.1f}) {err}, drove {rel.path_length_m:.0f} m in {rel.elapsed_s:.1f} s")
    for i, (pc, c, h) in enumerate(zip(r.planned_link_costs, r.link_costs, r.links_hold)):
        lines.append(f"  link {i}: cost planned {pc:.0f}, reached {c:.0f}, {'holds' if h else 'BROKEN'}")
    lines.append(f"  chain cost planned {r.chain_cost_planned:.0f}, reached {r.chain_cost:.0f}; "
                 f"{'every link holds' if all(r.links_hold) else 'the chain is broken'}")
    lines.append(f"  time {r.time_s:.1f} s (planning {r.plan_s:.1f} s, driving {r.drive_s:.1f} s)")
    if r.picture:
        lines.append(f"  picture written to {r.picture}")
    lines.append("MISSION OK" if r.success else "MISSION FAILED")
    return "\n".join(lines)
