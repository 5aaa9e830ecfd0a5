"""Placement of n vehicles to serve m units, and a patrol when they are too few (Algorithm 6).

Problem (Problem 3 of the dissertation, §3.4.3 and §3.7): given unit positions, choose few
regions of free space so that a vehicle anywhere in a region sees the units the region is
labelled with, and all units are served; then, with n vehicles, place vehicles into regions
and, where the placed vehicles do not form one relay network or regions are left without a
vehicle, let one vehicle patrol a tour that touches every piece.

Reference: Algorithm 6, eq. 3.10–3.13 and §3.7.3 of the dissertation.

1. Visibility polygons V(B_1)..V(B_m) of all units (capped by the range disk if given).
2. Their arrangement into faces by successive overlay (each face split by each polygon), so
   that every face lies wholly inside or outside each V(B_c) and carries its label y_P
   (eq. 3.10) by construction.
3. Greedy set cover: pick the label covering most uncovered units. As the dissertation says,
   the candidates contain the original polygons and the split ones; here the candidate for a
   face with label y is the whole connected piece of ⋂_{c ∈ y} V(B_c) holding that face,
   computed exactly from the visibility polygons (not from the face round-off), so that the
   region is as large as possible. Ties break by the score ŝ (eq. 3.11)
   ŝ(P) = γ·area(P) + Σ_{B_k ∈ y_P} [α − β·d(P, B_k)].
4. §3.7.3 with n vehicles and Γ the chosen regions (ordered by ŝ): |Γ| = 1 — one vehicle;
   |Γ| < n — one vehicle per region, and if the placed vehicles' relay graph G_A has several
   components one more vehicle patrols them; |Γ| ≥ n, |Γ| > 1 — n − 1 vehicles take the
   best regions and the last patrols the components (eq. 3.12: P_C = ⋃ V(q) over a
   component) and the uncovered regions Γ^U (eq. 3.13). The tour order is networkx's
   Christofides on the complete graph of motion costs between those polygons; the tour is
   then realised leg by leg by the motion planner as a collision-free path touching each.

Regions are shrunk by 1e-6 of the world's extent (as in recovery) so every point of a
returned region sees its label despite round-off. A vehicle's goal point is the deepest
point of its region, or, when that helps, another point of the region that sees more of
the vehicles placed before it (fewer components of G_A, so a shorter or no patrol).

Complexity: m visibility polygons; the arrangement has O(c²m⁴) faces in the worst case
(§3.7.2), in practice far fewer, built with O(m·|F|) polygon overlays; the set cover is O(m·|F|·min(m, |F|)); the component
graph needs O(κ²) planner region-to-region costs; Christofides is O(κ³).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import networkx as nx
import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry
from shapely.ops import polylabel

from planning.errors import SightlinkError
from planning.network import as_points_or_empty, components_of, relay_adjacency, validate_range
from planning.recovery import VisibilityCache, goal_pieces, region_margin
from planning.shortest_path import MotionPlanner, VisibilityGraphPlanner
from planning.visibility import visible
from planning.world import World, polygons_of, require_free

log = logging.getLogger(__name__)

__all__ = [
    "ScoreWeights",
    "Face",
    "Region",
    "Assignment",
    "Patrol",
    "Placement",
    "decompose",
    "set_cover",
    "place",
    "patrol_tour",
]


@dataclass(frozen=True)
class ScoreWeights:
    """α, β, γ of eq. 3.11. α = None picks a value that outweighs any area and distance."""

    alpha: float | None = None
    beta: float = 1.0
    gamma: float = 1.0


@dataclass(frozen=True, eq=False)
class Face:
    """A face of the arrangement of visibility polygons and its label y_P (eq. 3.10)."""

    polygon: Polygon
    label: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class Region:
    """A chosen goal region: every point of `polygon` sees every unit in `covers`."""

    polygon: Polygon
    covers: tuple[int, ...]
    score: float


@dataclass(frozen=True, eq=False)
class Assignment:
    """Vehicle `vehicle` stands at `goal` in region `region` (index into regions), or patrols."""

    vehicle: int
    region: int | None
    goal: np.ndarray
    patrol: bool = False


@dataclass(frozen=True, eq=False)
class Patrol:
    """The last vehicle's tour: it touches every polygon of `nodes` in `order`.

    `nodes` are the component polygons P_C (eq. 3.12) then the uncovered regions Γ^U;
    `node_kind[k]` says which ("component" with the vehicle indices, or "region" with the
    region index). `path` is the realised closed collision-free path (None if a leg was
    unreachable), `cost` its length and `tour_cost` the Christofides tour on `costs`, the
    motion costs between the polygons (the component graph G_A^CC, eq. 3.13).
    """

    nodes: tuple[BaseGeometry, ...]
    node_kind: tuple[tuple[str, tuple[int, ...]], ...]
    order: tuple[int, ...]
    path: np.ndarray | None
    cost: float
    tour_cost: float
    costs: np.ndarray


@dataclass(frozen=True, eq=False)
class Placement:
    """Result of `place`.

    Attributes
    ----------
    visibility : tuple[Polygon, ...]  V(B_j) of every unit.
    faces : tuple[Face, ...]          the arrangement with labels.
    regions : tuple[Region, ...]      Γ ordered by score ŝ, highest first.
    case : str                        "single", "static" or "patrol" (§3.7.3).
    assignments : tuple[Assignment, ...]
    components : tuple[tuple[int, ...], ...]  components of G_A among the placed vehicles.
    patrol : Patrol | None
    """

    visibility: tuple[Polygon, ...]
    faces: tuple[Face, ...]
    regions: tuple[Region, ...]
    case: str
    assignments: tuple[Assignment, ...]
    components: tuple[tuple[int, ...], ...]
    patrol: Patrol | None


def decompose(visibility: list[BaseGeometry]) -> list[Face]:
    """Faces of the arrangement of the polygons, each with its label y_P (eq. 3.10).

    Built by successive overlay: every face met by the next polygon V splits into F ∩ V
    (label + that unit) and F − V, and V's part outside all earlier polygons is a new face.
    Labels are thus exact by construction (no point-in-polygon guess on thin faces), and
    the faces tile the union of the polygons; slivers of round-off size are dropped.
    """
    vis = [v for v in visibility]
    if not vis:
        return []
    x0, y0, x1, y1 = shapely.total_bounds(np.asarray(vis, dtype=object))
    tiny = 1e-12 * max(x1 - x0, y1 - y0, 1.0) ** 2
    faces: list[Polygon] = []
    labels: list[tuple[int, ...]] = []
    covered = None
    for c, v in enumerate(vis):
        if v.is_empty:
            continue
        new_faces, new_labels = [], []
        if faces:
            arr = np.asarray(faces, dtype=object)
            meets = shapely.intersects(arr, v)
            inside = shapely.intersection(arr[meets], v)
            outside = shapely.difference(arr[meets], v)
            for k, f in enumerate(faces):
                if not meets[k]:
                    new_faces.append(f)
                    new_labels.append(labels[k])
            for k, i, o in zip(np.flatnonzero(meets), inside, outside):
                for part in polygons_of(i):
                    if part.area > tiny:
                        new_faces.append(part)
                        new_labels.append(labels[k] + (c,))
                for part in polygons_of(o):
                    if part.area > tiny:
                        new_faces.append(part)
                        new_labels.append(labels[k])
        rest = v if covered is None else v.difference(covered)
        for part in polygons_of(rest):
            if part.area > tiny:
                new_faces.append(part)
                new_labels.append((c,))
        covered = v if covered is None else covered.union(v)
        faces, labels = new_faces, new_labels
    return [Face(f, lab) for f, lab in zip(faces, labels)]


def _score(region: BaseGeometry, label: tuple[int, ...], units: np.ndarray,
           w: ScoreWeights, alpha: float) -> float:
    """ŝ of eq. 3.11."""
    d = shapely.distance(region, shapely.points(units[list(label)])) if label else np.zeros(0)
    return float(w.gamma * region.area + np.sum(alpha - w.beta * d))


def set_cover(visibility: list[BaseGeometry], faces: list[Face], units: np.ndarray,
              weights: ScoreWeights, alpha: float, margin: float) -> list[Region]:
    """Greedy set cover (Algorithm 6, lines 5–11) over the grown face regions."""
    m = len(units)
    if not faces:
        return []
    lab = np.zeros((len(faces), m), bool)
    for k, f in enumerate(faces):
        lab[k, list(f.label)] = True
    inner = shapely.point_on_surface(np.asarray([f.polygon for f in faces], dtype=object))
    todo = np.ones(m, bool)
    chosen: list[Region] = []
    meet: dict[tuple[int, ...], list[Polygon]] = {}
    while todo.any():
        gain = lab[:, todo].sum(axis=1)
        g = int(gain.max())
        if g == 0:  # cannot happen: a unit lies in its own visibility polygon
            raise SightlinkError("some unit is seen from nowhere; is it inside an obstacle?")
        best: Region | None = None
        tried: set[tuple[tuple[int, ...], int]] = set()
        for k in np.flatnonzero(gain == g):
            label = faces[k].label
            if label not in meet:
                inter = visibility[label[0]]
                for c in label[1:]:
                    inter = inter.intersection(visibility[c])
                meet[label] = polygons_of(inter)
            parts = meet[label]
            if not parts:
                continue
            # the connected piece of ⋂ V(B_c) that holds this face
            piece = int(np.argmin(shapely.distance(np.asarray(parts, dtype=object), inner[k])))
            if (label, piece) in tried:
                continue
            tried.add((label, piece))
            shrunk = goal_pieces(parts[piece], margin)
            if not shrunk:
                continue
            poly = shrunk[0]
            score = _score(poly, label, units, weights, alpha)
            if best is None or score > best.score:
                best = Region(poly, label, score)
        if best is None:
            raise SightlinkError("visibility regions too thin to place a vehicle in")
        chosen.append(best)
        todo[list(best.covers)] = False
        log.debug("set cover: region covering %s (score %.4g)", best.covers, best.score)
    return chosen


def _goal_point(region: Polygon, margin: float) -> np.ndarray:
    """Deepest point of the region (pole of inaccessibility), safely inside."""
    minx, miny, maxx, maxy = region.bounds
    tol = max(1e-3 * max(maxx - minx, maxy - miny), margin)
    p = polylabel(region, tolerance=tol)
    if not region.contains(p):
        p = region.point_on_surface()
    return np.array([p.x, p.y])


def _goal_points(world: World, regions: list[Region], margin: float, rng_range: float | None,
                 samples: int = 32) -> np.ndarray:
    """One goal point per region, chosen so that the placed vehicles see each other.

    Regions are taken in score order; the first gets its deepest point, each next one the
    candidate (its deepest point, then `samples` points spread over it) that sees the most
    goal points placed so far — so that G_A among the placed vehicles has few components.
    """
    rng = np.random.default_rng(0)  # fixed: the same input gives the same placement
    goals: list[np.ndarray] = []
    for g in regions:
        cands = [_goal_point(g.polygon, margin)]
        x0, y0, x1, y1 = g.polygon.bounds
        pts = rng.uniform((x0, y0), (x1, y1), (8 * samples, 2))
        pts = pts[shapely.contains_xy(g.polygon, pts[:, 0], pts[:, 1])][:samples]
        cands = np.vstack([cands, pts])
        if goals:
            seen = np.asarray(visible(world, cands, np.asarray(goals), sight_range=rng_range), bool)
            best = int(np.argmax(seen.sum(axis=1)))  # ties keep the deepest point (index 0)
        else:
            best = 0
        goals.append(cands[best])
    return np.asarray(goals, dtype=float).reshape(-1, 2)


def _tour_order(cost: np.ndarray) -> tuple[tuple[int, ...], float]:
    """Closed tour over all nodes by Christofides on the complete cost graph."""
    k = len(cost)
    if k == 1:
        return (0, 0), 0.0
    if k == 2:
        return (0, 1, 0), float(cost[0, 1] + cost[1, 0])
    g = nx.Graph()
    for a in range(k):
        for b in range(a + 1, k):
            g.add_edge(a, b, weight=float(cost[a, b]))
    cycle = nx.approximation.christofides(g, weight="weight")
    # rotate so that it starts (and ends) at node 0, for a stable presentation
    c = cycle[:-1]
    s = c.index(0)
    c = c[s:] + c[:s] + [0]
    return tuple(int(v) for v in c), float(sum(cost[a, b] for a, b in zip(c, c[1:])))


def patrol_tour(nodes: list[BaseGeometry], planner: MotionPlanner
                ) -> tuple[tuple[int, ...], np.ndarray | None, float, float, np.ndarray]:
    """Christofides order over `nodes` and a closed path touching each (eq. 3.12–3.13).

    Returns (order, path or None, realised length, tour cost, the cost matrix).
    """
    k = len(nodes)
    region_costs = getattr(planner, "region_costs", None)
    if region_costs is not None:
        cost = np.asarray(region_costs(nodes), dtype=float)
    else:  # a planner without set-to-set costs: from a point of one polygon into the other
        cost = np.zeros((k, k))
        for a in range(k):
            for b in range(a + 1, k):
                start = np.asarray(nodes[a].point_on_surface().coords[0])
                plan = planner(start, nodes[b])
                cost[a, b] = cost[b, a] = plan.cost if plan is not None else np.inf
    # an unreachable pair (free space in pieces) must still be a number for Christofides
    big = 1e3 * (float(cost[np.isfinite(cost)].max(initial=0.0)) + 1.0)
    order, tour_cost = _tour_order(np.where(np.isfinite(cost), cost, big))
    first = nodes[order[0]]
    starts = [np.asarray(first.point_on_surface().coords[0], dtype=float)]
    for other in (nodes[order[1]], nodes[order[-2]]):
        # where the first polygon meets a neighbour on the tour a leg costs nothing
        meet = polygons_of(first.intersection(other))
        if meet:
            starts.append(np.asarray(max(meet, key=lambda g: g.area).point_on_surface().coords[0]))
    best: tuple[np.ndarray | None, float] = (None, np.inf)
    tried = 0
    while starts and tried < 4:
        path, length = _realise(planner, nodes, order, starts.pop(0))
        tried += 1
        if path is not None and length < best[1] - 1e-9:
            best = (path, length)
            if len(path) > 1:  # the tour closes inside the first polygon: start there next
                starts.append(path[-1])
    if best[0] is None:
        log.warning("patrol: some polygon is unreachable")
    return order, best[0], float(best[1]), tour_cost, cost


def _realise(planner: MotionPlanner, nodes: list[BaseGeometry], order: tuple[int, ...],
             start: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Leg by leg from `start` into each polygon of the tour in turn; (path, length)."""
    p = np.asarray(start, dtype=float)
    path = [p]
    length = 0.0
    for v in order[1:]:
        leg = planner(p, nodes[v])
        if leg is None:
            return None, np.inf
        path.extend(leg.path[1:])
        length += leg.cost
        p = leg.path[-1]
    return np.asarray(path), length


def place(world: World, units, vehicles: int, *, sight_range: float | None = None,
          weights: ScoreWeights = ScoreWeights(), planner: MotionPlanner | None = None
          ) -> Placement:
    """Algorithm 6 and §3.7.3: regions, vehicle assignments and the patrol tour.

    Parameters
    ----------
    world : World
    units : array-like (m, 2), m >= 1
    vehicles : int
        Number n of vehicles available, n >= 1.
    sight_range : float, optional
        Line-of-sight range cap.
    weights : ScoreWeights
        α, β, γ of eq. 3.11.
    planner : MotionPlanner, optional
        Costs and paths for the patrol; `VisibilityGraphPlanner(world)` by default.

    Returns
    -------
    Placement

    Raises
    ------
    SightlinkError
        No units, n < 1, a unit outside free space, a bad range.
    """
    r = as_points_or_empty(units, "unit")
    if len(r) == 0:
        raise SightlinkError("at least one unit is needed")
    require_free(world, r, "unit")
    try:
        whole = float(vehicles) == int(vehicles) and vehicles >= 1
    except (TypeError, ValueError, OverflowError):  # not a number, NaN, infinity
        whole = False
    if not whole:
        raise SightlinkError(f"the number of vehicles must be a whole number >= 1, got {vehicles!r}")
    n = int(vehicles)
    rad = validate_range(sight_range)
    margin = region_margin(world)
    polys = VisibilityCache(world, rad)
    vis = [polys(p) for p in r]
    faces = decompose(vis)
    minx, miny, maxx, maxy = world.bounds
    diag = float(np.hypot(maxx - minx, maxy - miny))
    alpha = weights.alpha if weights.alpha is not None else \
        2.0 * (weights.gamma * world.free_space.area + weights.beta * diag * len(r)) + 1.0
    regions = set_cover(vis, faces, r, weights, alpha, margin)
    regions.sort(key=lambda g: -g.score)  # §3.7.3: priority by ŝ
    k = len(regions)
    if k == 1:
        case, placed = "single", 1
    elif k < n:
        case, placed = "static", k
    else:
        case, placed = "patrol", n - 1
    goals = _goal_points(world, regions[:placed], margin, rad)
    assignments = [Assignment(i, i, goals[i]) for i in np.arange(placed).tolist()]
    comps = components_of(relay_adjacency(world, goals, rad)) if placed else ()
    uncovered = list(np.arange(placed, k).tolist())
    nodes: list[BaseGeometry] = []
    kinds: list[tuple[str, tuple[int, ...]]] = []
    for comp in comps:
        union = shapely.union_all([polys(goals[v]) for v in comp])
        pieces = goal_pieces(union, margin)
        nodes.append(shapely.union_all(pieces) if pieces else union)
        kinds.append(("component", comp))
    for g in uncovered:
        nodes.append(regions[g].polygon)
        kinds.append(("region", (g,)))
    patrol = None
    if len(nodes) > 1 and placed < n:
        planner = planner or VisibilityGraphPlanner(world)
        order, path, length, tour_cost, costs = patrol_tour(nodes, planner)
        patrol = Patrol(tuple(nodes), tuple(kinds), order, path, length, tour_cost, costs)
        start = path[0] if path is not None else np.asarray(nodes[order[0]].point_on_surface().coords[0])
        assignments.append(Assignment(placed, None, np.asarray(start, dtype=float), patrol=True))
    elif len(nodes) > 1:
        log.warning("placement: %d relay components but no vehicle left to patrol", len(comps))
    log.info("placement: %d units, %d regions, %d vehicles, case %s, patrol %s",
             len(r), k, n, case, patrol is not None)
    return Placement(tuple(vis), tuple(faces), tuple(regions), case, tuple(assignments),
                     tuple(comps), patrol)
