"""Planning a mission before anything starts: the units' motion and the rovers' start positions.

The units' motion is drawn in free space (`sim.mobility`) or read from a BonnMotion file; the
rovers start where the state is communication-valid: a placement by Algorithm 6
(`planning.placement.place`, dissertation §3.7) for the units' start positions, spare rovers
beside a placed one. One placement per attempt, at most 20 attempts with reseeded motion.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planning.errors import SightlinkError
from planning.world import World
from sim.mission.spec import FIRST_UNIT, MissionSpec
from sim.mobility import Movement


def unit_motion(world: World, spec: MissionSpec) -> tuple[Movement, ...]:
    """The units' motion for the mission (ids FIRST_UNIT...)."""
    from sim import mobility

    ids = list(range(FIRST_UNIT, FIRST_UNIT + spec.units))
    if spec.units == 0:
        return ()
    if spec.mobility == "random_waypoint":
        return mobility.random_waypoint(world, spec.units, spec.duration_s, seed=spec.seed, ids=ids)
    if spec.mobility == "nomadic":
        groups = [3] * (spec.units // 3) + ([spec.units % 3] if spec.units % 3 else [])
        return mobility.nomadic(world, groups, spec.duration_s, seed=spec.seed, ids=ids)
    # every waypoint and walk of the file is checked against the world (units named as in the file)
    read = mobility.read_movements(spec.mobility, world=world)
    if len(read) < spec.units:
        raise SightlinkError(f"{spec.mobility} holds {len(read)} units, --units asks for {spec.units}")
    return tuple(Movement(FIRST_UNIT + k, m.waypoints) for k, m in enumerate(read[: spec.units]))


def initial_placement(world: World, units: np.ndarray, n: int, range_m: float | None,
                      rng: np.random.Generator) -> np.ndarray | None:
    """n vehicle positions at which the state with `units` is communication-valid, or None.

    Algorithm 6 (`planning.placement.place`) covers the units; its static placement may use
    fewer vehicles than there are: each spare one stands where it sees a placed vehicle, within
    10 m of it. Without units the vehicles stand in a small cluster that sees itself.
    """
    from planning.network import check_network
    from planning.placement import place
    from planning.visibility import visible_pairs

    if len(units):
        p = place(world, units, n, sight_range=range_m)
        if p.case not in ("single", "static"):
            return None
        points = [np.asarray(a.goal, float) for a in p.assignments if not a.patrol][:n]
    else:
        lo, hi = np.array(world.bounds[:2]), np.array(world.bounds[2:])
        cand = rng.uniform(lo, hi, (256, 2))
        cand = cand[world.contains(cand)]
        if not len(cand):
            return None
        points = [cand[0]]
    for _ in range(64 * n):  # a bounded search: a vehicle that sees nothing near it leaves None
        if len(points) >= n:
            break
        base = points[int(rng.integers(len(points)))]
        r = 10.0 * np.sqrt(rng.random(64))
        a = rng.uniform(0, 2 * np.pi, 64)
        cand = base + np.c_[r * np.cos(a), r * np.sin(a)]
        cand = cand[world.contains(cand) & (np.hypot(*(cand - base).T) > 2.0)]
        if not len(cand):
            continue
        ok = visible_pairs(world, np.repeat(base[None], len(cand), 0), cand, sight_range=range_m)
        if ok.any():
            points.append(cand[int(np.flatnonzero(ok)[0])])
    if len(points) < n:
        return None
    q = np.array(points, float)
    return q if check_network(world, q, units.reshape(-1, 2), sight_range=range_m).valid else None


@dataclass(frozen=True, eq=False)
class Plan:
    world: World
    world_ref: str
    movements: tuple[Movement, ...]
    starts: np.ndarray  # (n, 2) vehicle start positions


def plan_mission(spec: MissionSpec, movements: Sequence[Movement] | None = None,
                 starts: np.ndarray | None = None) -> Plan:
    """The world, the units' motion and the rovers' start positions (given ones are checked)."""
    from planning.loaders import load_world
    from planning.network import check_network

    world = load_world(spec.world)
    if world.origin is None:
        raise SightlinkError(f"world '{world.name}' has no origin; the simulated autopilots and gpsd need one")
    ref = os.path.abspath(spec.world) if os.path.exists(spec.world) else spec.world
    rng = np.random.default_rng(spec.seed)
    if movements is not None:
        movements = tuple(movements)
    for attempt in range(20):
        moves = movements if movements is not None else unit_motion(
            world, spec if attempt == 0 else _reseeded(spec, attempt))
        u = np.array([m.position(0.0) for m in moves], float).reshape(-1, 2)
        if starts is not None:
            q = np.asarray(starts, float).reshape(-1, 2)
            if len(q) != spec.vehicles:
                raise SightlinkError(f"{spec.vehicles} vehicles need {spec.vehicles} start positions, got {len(q)}")
            if not check_network(world, q, u, sight_range=spec.range_m).valid:
                raise SightlinkError("the given start positions do not make a valid state")
            return Plan(world, ref, moves, q)
        q = initial_placement(world, u, spec.vehicles, spec.range_m, rng)
        if q is not None:
            return Plan(world, ref, moves, q)
        if movements is not None:
            break
    raise SightlinkError(f"no valid start for {spec.vehicles} vehicles and these units on '{world.name}' "
                         f"with range {spec.range_m} (try more --vehicles, a longer --range or another --seed)")


def _reseeded(spec: MissionSpec, attempt: int) -> MissionSpec:
    from dataclasses import replace

    return replace(spec, seed=spec.seed * 1000 + attempt)
