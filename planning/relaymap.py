"""The communication map: optimal relay chains from a static operator (dissertation §2.4).

Problem (MULTI-RELAY CHAIN, Problem 1): given the operator s, a unit r and at most K relays
standing on grid nodes, find relay positions q_1..q_k (k ≤ K) minimising the chain cost
f_C^L = f_C(s, q_1) + Σ f_C(q_i, q_{i+1}) + f_C(q_k, r) of eq. (2.4); k = 0 is the direct link.

Grid: square cells of side `step` tile the bounding box of the boundary from its min corner;
a node is a cell centre in free space (the set Ω of §2.4).

Algorithm 1 of the dissertation explores the layered graph 𝒢 (eq. 2.6–2.7) breadth first and
keeps, per layer, a node only where it improves on every earlier layer. The same structure is
kept here as two arrays instead of one object per node:

    dist[k, v]   = least cost of a chain s → … → v in which v is reached with at most
                   k relays before it (layer l_{k+1} of 𝒢 together with all earlier layers),
    parent[k, v] = the node before v on that chain (-1: the operator), to be read in layer k-1,

computed by hop-limited min-plus relaxations over the n×n cost matrix C:
dist[0] = f_C(s, ·) and dist[k] = min(dist[k-1], min_u dist[k-1, u] + C[u, ·]), where only the
rows u that improved in layer k-1 can improve layer k (a Bellman–Ford frontier).

A chain to any unit position r with at most k ≤ M relays then needs one vectorised pass,
min(f_C(s, r), min_u dist[k-1, u] + f_C(u, r)), and a walk back along `parent`: the map is built
once for (world, operator, link model, grid, M) and reused while the unit moves or the number of
relays changes. The shadow region Φ^k of eq. (2.8) is {v : dist[k, v] = ∞}.

Complexity: building is O(n²) link costs plus O(M·n·f) for the relaxations (f ≤ n frontier
rows per layer), memory O(n²) for C during the build and O(M·n) for the map; a chain costs
O(n) link costs plus O(n + k).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, BinaryIO, Callable

import numpy as np
from numpy.typing import ArrayLike

from planning.errors import BadParameter, SightlinkError, TooLarge
from planning.linkmodel import LinkModel, cost_matrix, link_costs, link_costs_from

if TYPE_CHECKING:
    from planning.world import World

log = logging.getLogger(__name__)

#: a grid with more nodes than this needs `force=True` (`--force` on the CLI)
MAX_NODES = 200_000

#: largest n×n link-cost matrix kept in memory while building (float64 bytes); beyond it the
#: rows are recomputed for every layer (slower, memory O(n))
DENSE_BYTES = 2 << 30

#: memory a map build may take (bytes) unless `max_bytes` says otherwise; estimated from the
#: grid, the relay count and the link graph before anything large is allocated
MAX_BUILD_BYTES = 2 << 30

#: most relays a map or chain may be built for (a chain of more relays than grid nodes
#: cannot exist; the check keeps a damaged file's number from sizing arrays)
MAX_RELAYS = 100_000

#: format tag of saved maps
MAP_FORMAT = "sightlink-communication-map/1"

#: cost-matrix entries per min-plus block (bounds the temporaries)
_RELAX_PAIRS = 1 << 20

#: relative margin a longer chain must win by; ties keep the chain with fewer relays
_TIE = 1e-12

ProgressFn = Callable[[str, float], None]


@dataclass(frozen=True)
class Grid:
    """Grid nodes: centres of the square cells (side `step`) that lie in free space.

    `points` (n, 2) are the node positions; `cells` (n, 2) their (column, row) cell indices;
    `shape` = (columns, rows) of the tiling of the boundary's bounding box from `corner`.
    """

    step: float
    corner: tuple[float, float]
    shape: tuple[int, int]
    points: np.ndarray = field(repr=False)
    cells: np.ndarray = field(repr=False)

    @property
    def n(self) -> int:
        return len(self.points)


def default_step(world: World) -> float:
    """The default grid step: the longer side of the bounding box over 32 (≈ 1,000 cells)."""
    minx, miny, maxx, maxy = world.bounds
    return max(maxx - minx, maxy - miny) / 32.0


def make_grid(world: World, step: float | None = None, *, force: bool = False, max_nodes: int = MAX_NODES) -> Grid:
    """The grid of `world` with cell side `step` (default :func:`default_step`).

    Raises
    ------
    SightlinkError
        `step` not a finite number > 0, no node in free space, or more than `max_nodes`
        nodes (or cells) without `force`.
    """
    if step is None:
        step = default_step(world)
    if isinstance(step, bool) or not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
        raise BadParameter("step", step, "a finite number > 0")
    minx, miny, maxx, maxy = world.bounds
    nx = max(1, math.ceil((maxx - minx) / step - 1e-9))
    ny = max(1, math.ceil((maxy - miny) / step - 1e-9))
    cells_total = nx * ny
    # counting free cells needs a point test per cell: refuse absurd tilings before trying
    if not force and cells_total > 50 * max_nodes:
        raise TooLarge("grid cells", cells_total, 50 * max_nodes, parameter="max_nodes",
                       hint=f"grid step {step:g} tiles {cells_total:,} cells; a larger step gives fewer")
    rows = []
    for j0 in range(0, ny, max(1, 1_000_000 // nx)):
        j1 = min(ny, j0 + max(1, 1_000_000 // nx))
        ii, jj = np.meshgrid(np.arange(nx), np.arange(j0, j1))
        cells = np.column_stack([ii.ravel(), jj.ravel()])
        pts = np.column_stack([minx + (cells[:, 0] + 0.5) * step, miny + (cells[:, 1] + 0.5) * step])
        keep = world.contains(pts)
        rows.append((cells[keep], pts[keep]))
    cells = np.concatenate([c for c, _ in rows]) if rows else np.zeros((0, 2), int)
    points = np.concatenate([p for _, p in rows]) if rows else np.zeros((0, 2))
    if len(points) == 0:
        raise SightlinkError(f"grid step {step:g} leaves no node in the free space of world '{world.name}'")
    if not force and len(points) > max_nodes:
        raise TooLarge("grid nodes", len(points), max_nodes, parameter="max_nodes",
                       hint=f"grid step {step:g} gives {len(points):,} nodes; a larger step gives fewer")
    return Grid(step=float(step), corner=(float(minx), float(miny)), shape=(nx, ny),
                points=points, cells=cells.astype(np.int64))


def map_bytes(n: float, max_relays: int, kind: str = "stream", pairs: float = 0, stored: int = 0) -> float:
    """Estimated peak bytes of a communication map build on n grid nodes with M relays.

    The grid (32 bytes a node), the M+1 layers of distances and parents with their
    temporaries, and the links between nodes as the build holds them (:class:`_BuildPlan`):
    ``bits`` a bit per ordered pair, ``rows`` `pairs` sparse links of `stored` cost bytes
    each, ``dense`` the n×n matrix, ``stream`` one block of rows, ``given`` nothing more
    (the caller's matrix). ``stream`` is the least any build on n nodes needs.
    """
    M = max_relays
    need = 32 * n + (M + 1) * n * (8 + 4) + 4 * n * 8
    if M == 0 or kind == "given":
        return need
    if kind == "bits":
        return need + n * math.ceil(n / 64) * 8
    if kind == "rows":
        # candidates (index, flag, cost) and both directions of the links kept
        return need + pairs * (4 + 1 + stored) + 2 * pairs * (4 + stored) + (1 << 18) * 64
    if kind == "dense":
        return need + n * n * 8 + _BLOCK_TEMP
    return need + _BLOCK_TEMP


def grid_for(world: World, step: float | None = None, max_relays: int = 0, *,
             need: Callable[[float], float] | None = None, force: bool = False,
             max_bytes: float = MAX_BUILD_BYTES) -> Grid:
    """The grid of cell side `step` (:func:`make_grid`), refused before it is built when the
    work on it would need more than `max_bytes`.

    `need(n)` is that work's peak bytes on n nodes; by default the least a map build with
    `max_relays` relays needs (:func:`map_bytes`). It is asked first for the node count the
    free share of the bounding box gives — so a tiny step is refused in microseconds, not
    after minutes of tiling — and again for the grid's own count.

    Raises
    ------
    BadParameter
        `step` not a finite number > 0, or more than the world's extent.
    TooLarge
        the estimate is over `max_bytes` (parameter ``max_bytes``), or (without `force`) the
        grid has too many nodes.
    """
    step = default_step(world) if step is None else step
    if isinstance(step, bool) or not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
        raise BadParameter("grid_step", step, "a finite number > 0")
    minx, miny, maxx, maxy = world.bounds
    extent = max(maxx - minx, maxy - miny)
    if step > extent:
        raise BadParameter("grid_step", step, f"at most the world's extent, {extent:g} m")
    need = (lambda n: map_bytes(n, max_relays)) if need is None else need
    share = world.free_space.area / max((maxx - minx) * (maxy - miny), 1e-300)
    # in floats: a step of 1e-300 makes a count no int holds
    n = (float(maxx - minx) / step + 1) * (float(maxy - miny) / step + 1) * share
    count = f"about {n:,.4g}" if n < 1e300 else "more than 1e300"
    _refuse(need(n), max_bytes, f"{count} grid nodes and {max_relays} relays")
    grid = make_grid(world, step, force=force)
    _refuse(need(grid.n), max_bytes, f"{grid.n:,} grid nodes and {max_relays} relays")
    return grid


def _refuse(need: float, max_bytes: float, what: str) -> None:
    if not need <= max_bytes:
        raise TooLarge("memory", need, max_bytes, "bytes", parameter="max_bytes",
                       hint=f"{what}; a larger grid step or fewer relays need less")


def world_hash(world: World) -> str:
    """Hash of what a map depends on in the world: geometry and obstacle properties."""
    h = hashlib.sha256(world.digest.encode())
    h.update(json.dumps(list(world.obstacle_properties), sort_keys=True, default=str).encode())
    return h.hexdigest()[:24]


@dataclass(frozen=True)
class Chain:
    """An optimal relay chain operator → relays → unit (eq. 2.4).

    `relays` (k, 2) in order from the operator; `relay_nodes` their grid node indices;
    `links` (k+1, 2, 2) and `link_costs` (k+1,) the links in order. Infeasible: cost = inf,
    no relays, no links.
    """

    operator: tuple[float, float]
    unit: tuple[float, float]
    max_relays: int
    feasible: bool
    cost: float
    relays: np.ndarray = field(repr=False)
    relay_nodes: np.ndarray = field(repr=False)
    links: np.ndarray = field(repr=False)
    link_costs: np.ndarray = field(repr=False)

    @property
    def relays_used(self) -> int:
        return len(self.relays)


@dataclass(frozen=True, eq=False)
class CommunicationMap:
    """The communication map M_c^s of Algorithm 1 for one operator position.

    Build with :meth:`build`; query with :meth:`chain` and :meth:`shadow`. `dist` and `parent`
    are (M+1, n) arrays as described in the module docstring.
    """

    world: World = field(repr=False)
    operator: tuple[float, float]
    model: LinkModel
    grid: Grid = field(repr=False)
    max_relays: int
    dist: np.ndarray = field(repr=False)
    parent: np.ndarray = field(repr=False)

    # ------------------------------------------------------------------ building
    @classmethod
    def build(
        cls,
        world: World,
        operator: ArrayLike,
        model: LinkModel,
        grid: Grid,
        max_relays: int,
        progress: ProgressFn | None = None,
        costs: np.ndarray | None = None,
        max_bytes: float = MAX_BUILD_BYTES,
    ) -> "CommunicationMap":
        """Algorithm 1: the layered hop-limited shortest paths from `operator`.

        Parameters
        ----------
        world, operator : the world and the operator's position (in free space).
        model : link cost model; grid : from :func:`make_grid`; max_relays : M ≥ 0.
        progress : optional callback(stage, fraction) for long builds.
        costs : optional precomputed (n, n) grid cost matrix (symmetric, diagonal inf).
        max_bytes : memory the build may take; estimated before anything large is allocated.

        The links between grid nodes are kept as the cheapest form that holds them (see
        :func:`_build_plan`): a bit per pair or sparse rows for the LoS model, sparse rows
        for any model with a range, else the dense n×n matrix (or, past `DENSE_BYTES`, rows
        recomputed per layer).

        Raises
        ------
        SightlinkError
            operator outside free space, M < 0.
        TooLarge
            the build would need more than `max_bytes`.
        """
        from planning.world import require_free

        s = require_free(world, operator, "operator")[0]
        M = _check_relays(max_relays, "max_relays")
        P = grid.points
        n = len(P)
        if costs is not None and np.shape(costs) != (n, n):
            raise ValueError(f"costs must be an ({n}, {n}) matrix, got {np.shape(costs)}")
        plan = _build_plan(world, model, n, M, costs is not None)
        estimate = plan.bytes(P, model)
        if estimate > max_bytes:
            raise TooLarge("memory", estimate, max_bytes, "bytes", parameter="max_bytes",
                           hint=f"{n:,} grid nodes and {M} relays ({plan.kind} link graph); a larger grid "
                                f"step or a range needs less")
        c0 = link_costs_from(world, model, s, P)
        graph = None
        stream = False
        stage = (lambda name: (lambda f: progress(name, f))) if progress else (lambda name: None)
        if M > 0 and costs is None:
            log.info("communication map: links of %d grid nodes (%s)", n, plan.kind)
            if plan.kind in ("bits", "rows"):
                graph = _link_graph(world, model, P, plan.kind, stage("link costs"))
                log.info("communication map: link graph of %.1f MB", graph.nbytes / 1e6)
            elif plan.kind == "dense":
                costs = cost_matrix(world, model, P, progress=stage("link costs"))
            else:
                # too big to hold: evaluate the rows each layer needs, M times over
                log.warning("communication map: %d nodes, link costs recomputed per layer (no %.1f GB matrix)",
                            n, n * n * 8 / 1e9)
                stream = True
        dist = np.empty((M + 1, n))
        parent = np.full((M + 1, n), -1, dtype=np.int32)
        dist[0] = c0
        frontier = np.flatnonzero(np.isfinite(c0))
        for k in range(1, M + 1):
            dist[k] = dist[k - 1]
            parent[k] = parent[k - 1]
            if graph is not None:
                from planning.linkgraph import relax

                relax(graph, P, dist[k - 1], frontier, dist[k], parent[k], _TIE)
            elif stream:
                def block(v0, v1, F, _P=P):
                    c = cost_matrix(world, model, _P[v0:v1], _P[F])
                    c[F[None, :] == np.arange(v0, v1)[:, None]] = np.inf  # no link to itself
                    return c
                _relax(dist[k - 1], block, frontier, dist[k], parent[k],
                       progress=(lambda f, k=k: progress(f"layer {k + 1} of {M + 1}", f)) if progress else None)
            else:
                _relax(dist[k - 1], costs, frontier, dist[k], parent[k])
            frontier = np.flatnonzero(dist[k] < dist[k - 1])
            log.info("communication map: layer %d, %d nodes improved", k + 1, len(frontier))
            if progress:
                progress("layers", k / M)
        return cls(world=world, operator=(float(s[0]), float(s[1])), model=model, grid=grid,
                   max_relays=M, dist=dist, parent=parent)

    # ------------------------------------------------------------------ queries
    def chain(self, unit: ArrayLike, k: int | None = None) -> Chain:
        """The optimal chain to `unit` (any position in free space) with at most k ≤ M relays.

        Raises
        ------
        SightlinkError
            unit outside free space, k < 0 or k > M.
        """
        from planning.world import as_points, require_free

        pts = as_points(unit, "unit")
        if len(pts) != 1:
            raise SightlinkError(f"a chain serves one unit, got {len(pts)} positions")
        r = pts[0]
        at = self._node_at(r)
        if at < 0:  # grid nodes are in free space by construction
            require_free(self.world, r, "unit")
        k = self.max_relays if k is None else _check_relays(k, "relays")
        if k > self.max_relays:
            raise BadParameter("relays", k, f"at most {self.max_relays}, the relays the communication map "
                                            f"was built for (rebuild it for more)")
        s = np.asarray(self.operator)
        P = self.grid.points
        if at >= 0:
            # a unit on a grid node is in the map already (the dissertation's chain extraction)
            best, last = float(self.dist[0, at]), -1
            if k > 0 and self.dist[k, at] < best * (1 - _TIE) and self.parent[k, at] >= 0:
                best, last = float(self.dist[k, at]), int(self.parent[k, at])
        elif k > 0:
            best, last = self._best_last_relay(r, k)
        else:
            best, last = float(link_costs(self.world, self.model, s[None], r[None])[0]), -1
        if not math.isfinite(best):
            return Chain(self.operator, (float(r[0]), float(r[1])), k, False, math.inf,
                         np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 2, 2)), np.zeros(0))
        nodes = []
        layer, v = k - 1, last
        while v >= 0:
            nodes.append(v)
            v = int(self.parent[layer, v])
            layer -= 1
        nodes = np.array(nodes[::-1], dtype=np.int64)
        relays = P[nodes]
        stops = np.vstack([s[None], relays, r[None]])
        links = np.stack([stops[:-1], stops[1:]], axis=1)
        if self.model.kind == "los":
            # every link of the chain is known to be a line of sight (the map, and the last
            # link's own test): only its α·d² is left, as link_costs computes it
            d = np.hypot(*(links[:, 1] - links[:, 0]).T)
            costs = self.model.alpha * d * d
        else:
            costs = link_costs(self.world, self.model, links[:, 0], links[:, 1])
        return Chain(self.operator, (float(r[0]), float(r[1])), k, True, float(costs.sum()),
                     relays, nodes, links, costs)

    def _best_last_relay(self, r: np.ndarray, k: int) -> tuple[float, int]:
        """min_u dist[k-1, u] + f_C(u, r) against the direct link f_C(s, r), best first.

        f_C(u, r) ≥ model.free_cost(|u r|), so nodes are tried in order of that lower bound
        and the search stops once the bound reaches the best chain found: exact, and usually
        a few dozen link tests instead of n. Deep in a shadow, the rest are done in one pass.
        Returns (cost, last relay node or -1 for the direct link).
        """
        P = self.grid.points
        prev = self.dist[k - 1]
        lb = prev + self.model.free_cost(np.hypot(*(P - r).T))
        finite = np.flatnonzero(lb < np.inf)
        order = finite[np.argsort(lb[finite], kind="stable")]
        # the direct link and the most promising relays in one vectorised call
        idx = order[:16]
        c = link_costs(self.world, self.model, np.vstack([P[idx], self.operator]), np.broadcast_to(r, (len(idx) + 1, 2)))
        best, last = float(c[-1]), -1
        exact = prev[idx] + c[:-1]
        if len(idx):
            j = int(np.argmin(exact))
            if exact[j] < best * (1 - _TIE):  # prefer fewer relays on near ties
                best, last = float(exact[j]), int(idx[j])
        i, batch = len(idx), 64
        while i < len(order) and lb[order[i]] < best * (1 - _TIE):
            if i + batch > len(order) // 4:  # many candidates: one vectorised pass over the rest
                idx = order[i:]
                exact = prev[idx] + link_costs_from(self.world, self.model, r, P[idx])
            else:
                idx = order[i:i + batch]
                exact = prev[idx] + link_costs(self.world, self.model, P[idx], np.broadcast_to(r, (len(idx), 2)))
            j = int(np.argmin(exact))
            # prefer fewer relays (the direct link, or an earlier candidate) on near ties
            if exact[j] < best * (1 - _TIE):
                best, last = float(exact[j]), int(idx[j])
            i += len(idx)
            batch *= 4
        return best, last

    def _node_at(self, r: np.ndarray) -> int:
        """Index of the grid node at position r (within the world's tolerance), else -1."""
        g = self.grid
        c = np.floor((r - np.asarray(g.corner)) / g.step)
        nx, ny = g.shape
        if not (0 <= c[0] < nx and 0 <= c[1] < ny):  # off the grid (and no cast of 1e308 cells)
            return -1
        c = c.astype(np.int64)
        lookup = self._cell_lookup()
        i = lookup.get((int(c[0]), int(c[1])), -1)
        if i >= 0 and np.hypot(*(g.points[i] - r)) <= self.world.tol:
            return i
        return -1

    def _cell_lookup(self) -> dict:
        cache = self.__dict__.get("_lookup")
        if cache is None:
            cache = {(int(a), int(b)): i for i, (a, b) in enumerate(self.grid.cells)}
            object.__setattr__(self, "_lookup", cache)
        return cache

    def shadow(self, k: int) -> np.ndarray:
        """Indices of the grid nodes that k relays cannot serve: Φ^k of eq. (2.8)."""
        k = _check_relays(k, "relays")
        if k > self.max_relays:
            raise BadParameter("relays", k, f"at most {self.max_relays}, the relays the communication map "
                                            f"was built for")
        return np.flatnonzero(~np.isfinite(self.dist[k]))

    # ------------------------------------------------------------------ persistence
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild the map, as arrays (for `np.savez`)."""
        meta = {
            "format": MAP_FORMAT,
            "world_hash": world_hash(self.world),
            "world_name": self.world.name,
            "operator": list(self.operator),
            "model": self.model.params(),
            "max_relays": self.max_relays,
            "grid": {"step": self.grid.step, "corner": list(self.grid.corner), "shape": list(self.grid.shape)},
        }
        return {
            "meta": np.array(json.dumps(meta)),
            "world": np.array(json.dumps(self.world.to_geojson())),
            "points": self.grid.points,
            "cells": self.grid.cells,
            "dist": self.dist,
            "parent": self.parent,
        }

    @classmethod
    def from_arrays(cls, arrays, world=None) -> "CommunicationMap":
        """Inverse of :meth:`to_arrays`; with `world`, check that the map was built for it.

        Raises
        ------
        SightlinkError
            not a communication map, inconsistent arrays, or built for another world.
        """
        from planning.loaders import world_from_geojson

        try:
            meta = json.loads(str(arrays["meta"][()]))
            if meta.get("format") != MAP_FORMAT:
                raise SightlinkError(f"not a sightlink communication map (format {meta.get('format')!r})")
            stored = world_from_geojson(json.loads(str(arrays["world"][()])), name=meta.get("world_name"))
            points = np.asarray(arrays["points"], dtype=float)
            cells = np.asarray(arrays["cells"], dtype=np.int64)
            dist = np.asarray(arrays["dist"], dtype=float)
            parent = np.asarray(arrays["parent"], dtype=np.int32)
            model = LinkModel.from_params(meta["model"])
            M = int(meta["max_relays"])
            g = meta["grid"]
            grid = Grid(step=float(g["step"]), corner=tuple(map(float, g["corner"])),
                        shape=tuple(map(int, g["shape"])), points=points, cells=cells)
            operator = tuple(map(float, meta["operator"]))
        except SightlinkError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise SightlinkError(f"not a valid communication map ({type(exc).__name__}: {exc})") from None
        n = len(points)
        if (points.shape != (n, 2) or cells.shape != (n, 2) or dist.shape != (M + 1, n)
                or parent.shape != (M + 1, n) or M < 0 or np.isnan(dist).any()
                or (parent < -1).any() or (parent >= n).any() or (parent[:1] != -1).any()
                or (dist < 0).any() or len(operator) != 2):
            raise SightlinkError("communication map is damaged: its arrays do not fit together")
        if world_hash(stored) != meta["world_hash"]:
            raise SightlinkError("communication map is damaged: its world does not match its hash")
        if world is not None and world_hash(world) != meta["world_hash"]:
            raise SightlinkError(f"communication map was built for world '{stored.name}', "
                                 f"not for '{world.name}'; rebuild it for this world")
        return cls(world=world if world is not None else stored, operator=operator, model=model,
                   grid=grid, max_relays=M, dist=dist, parent=parent)

    def save(self, fp: BinaryIO) -> None:
        """Write the map as `.npz` to an open binary file (the caller owns the file)."""
        np.savez_compressed(fp, **self.to_arrays())

    @classmethod
    def read(cls, path, world=None, max_bytes: int = MAX_BUILD_BYTES) -> "CommunicationMap":
        """A map saved by :meth:`save` at `path`, read through :mod:`planning.inputs` (at most
        `max_bytes` on disk and inflated, every member checked before it is inflated) and its
        record checked before any array is used; see :meth:`from_arrays`.

        Raises
        ------
        SightlinkError
            unreadable, too large, not a communication map, damaged, or built for another
            world than `world`.
        """
        from planning import inputs

        arrays = inputs.read_npz(path, what="communication map", max_bytes=max_bytes, max_inflated=max_bytes)
        where = f"communication map {path}"
        for key in ("meta", "world"):
            a = arrays.get(key)
            if a is None or a.shape != () or a.dtype.kind != "U":
                raise SightlinkError(f"{where}: not a sightlink communication map (no {key!r} record)")
        meta = inputs.loads_json(str(arrays["meta"][()]), what=f"{where}: meta")
        inputs.loads_json(str(arrays["world"][()]), what=f"{where}: world")
        try:
            g = meta["grid"]
            inputs.finite(g["step"], "grid step", lo=1e-9)
            [inputs.finite(c, "grid corner") for c in g["corner"]]
            [inputs.whole(c, "grid shape", 1, 10**9) for c in g["shape"]]
            [inputs.finite(c, "operator") for c in meta["operator"]]
            inputs.whole(meta["max_relays"], "max relays", 0, MAX_RELAYS)
        except SightlinkError as exc:
            raise SightlinkError(f"{where}: damaged ({exc})") from None
        except (KeyError, TypeError, IndexError):
            raise SightlinkError(f"{where}: not a sightlink communication map (its record lacks fields)") from None
        return cls.from_arrays(arrays, world)

    @classmethod
    def load(cls, fp: BinaryIO, world=None) -> "CommunicationMap":
        """Read a map written by :meth:`save` from an open binary file; see :meth:`from_arrays`."""
        try:
            data = fp.read()
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except SightlinkError:
            raise
        except Exception as exc:  # zipfile, pickle refusal, truncated data: all "not a map"
            raise SightlinkError(f"not a readable communication map ({type(exc).__name__})") from None
        return cls.from_arrays(arrays, world)


@dataclass(frozen=True)
class MapResult:
    """A communication map on its grid, and the seconds each stage took (`grid`, `build`)
    by the caller's clock (empty without one)."""

    map: CommunicationMap
    timing: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ChainResult:
    """The relay chain of :func:`relay_chain`, the map it was read from, and the seconds of
    each stage (`grid`, `build`, `chain`) by the caller's clock (empty without one)."""

    map: CommunicationMap
    chain: Chain
    timing: dict = field(default_factory=dict)


def communication_map(world: World, operator: ArrayLike, max_relays: int, model: LinkModel,
                      step: float | None = None, *, force: bool = False, max_bytes: float = MAX_BUILD_BYTES,
                      progress: ProgressFn | None = None, clock: Callable[[], float] | None = None) -> MapResult:
    """The grid of `step` (:func:`grid_for`: the memory estimated before it is built) and the
    communication map on it (Algorithm 1, :meth:`CommunicationMap.build`).

    `clock` is the caller's (e.g. ``time.perf_counter``); planning reads no clock itself.
    Raises as :func:`grid_for` and :meth:`CommunicationMap.build`.
    """
    timing: dict = {}
    t = clock() if clock else 0.0
    grid = grid_for(world, step, max_relays, force=force, max_bytes=max_bytes)
    if clock:
        timing["grid"], t = clock() - t, clock()
    cmap = CommunicationMap.build(world, operator, model, grid, max_relays, progress=progress, max_bytes=max_bytes)
    if clock:
        timing["build"] = clock() - t
    return MapResult(cmap, timing)


def relay_chain(world: World, operator: ArrayLike, unit: ArrayLike, max_relays: int, model: LinkModel,
                step: float | None = None, *, force: bool = False, max_bytes: float = MAX_BUILD_BYTES,
                progress: ProgressFn | None = None, clock: Callable[[], float] | None = None) -> ChainResult:
    """The least-cost chain of at most `max_relays` relays from `operator` to `unit` (eq. 2.4):
    grid, communication map (Algorithm 1), chain. The one composition behind `relay-chain`
    and the simulated mission.

    Raises as :func:`communication_map` and :meth:`CommunicationMap.chain`.
    """
    built = communication_map(world, operator, max_relays, model, step, force=force, max_bytes=max_bytes,
                              progress=progress, clock=clock)
    t = clock() if clock else 0.0
    chain = built.map.chain(unit, max_relays)
    timing = dict(built.timing)
    if clock:
        timing["chain"] = clock() - t
    return ChainResult(built.map, chain, timing)


@dataclass(frozen=True)
class _BuildPlan:
    """How a build holds the links between grid nodes.

    ``bits``: LoS, no range — a bit per ordered pair; ``rows``: a range — sparse rows of the
    pairs in range that link; ``dense``: the n×n cost matrix; ``stream``: rows recomputed
    per layer; ``given``: the caller's matrix.
    """

    kind: str
    n: int
    max_relays: int

    def bytes(self, points: np.ndarray, model: LinkModel) -> float:
        """Estimated peak memory of the build (:func:`map_bytes` for this plan)."""
        if self.kind == "rows" and self.max_relays > 0:
            from planning.linkgraph import count_pairs_in_range

            return map_bytes(self.n, self.max_relays, "rows", count_pairs_in_range(points, model.range),
                             0 if model.kind == "los" else 8)
        return map_bytes(self.n, self.max_relays, self.kind)


#: temporaries of a block of link costs (cost_matrix's blocks of about a million pairs)
_BLOCK_TEMP = 64 << 20


def _build_plan(world: World, model: LinkModel, n: int, M: int, given: bool) -> _BuildPlan:
    if given:
        return _BuildPlan("given", n, M)
    if M > 0 and _link_graph_ready(world, n):
        if model.range is not None:
            return _BuildPlan("rows", n, M)
        if model.kind == "los":
            return _BuildPlan("bits", n, M)
    return _BuildPlan("dense" if n * n * 8 <= DENSE_BYTES else "stream", n, M)


#: numpy seconds of a grid's line of sight past which compiling the link graph's kernels
#: (about 20 s, once per install) pays even in one build
_LINK_GRAPH_COMPILE_S = 30.0


def _link_graph_ready(world: World, n: int) -> bool:
    """Whether the compiled link graph serves a grid of n nodes (as the LoS kernel would for
    its n(n−1)/2 pairs; small grids keep the plain matrix)."""
    import os

    from planning import visibility

    seconds = visibility.numpy_seconds("matrix", n, n, len(world.edges))
    if visibility.compiled_grid(world, visibility.kernel(world), "matrix", seconds) is None:
        return False
    if os.environ.get("SIGHTLINK_JIT") == "1" or seconds >= _LINK_GRAPH_COMPILE_S:
        return True
    from planning import linkgraph

    return linkgraph.ready() or linkgraph.cached()


def _link_graph(world: World, model: LinkModel, points: np.ndarray, kind: str, progress):
    from planning import linkgraph, visibility

    g = visibility.compiled_grid(world, visibility.kernel(world), "matrix", np.inf)
    _, snapped = visibility.free_and_snapped(world, visibility.kernel(world), g, points)
    if kind == "bits":
        return linkgraph.los_bits(g, snapped, model.alpha, progress)
    if model.kind == "los":
        return linkgraph.los_rows(g, points, model.alpha, model.range, snapped=snapped, progress=progress)
    return linkgraph.los_rows(None, points, model.alpha, model.range,
                              link_costs=lambda a, b: link_costs(world, model, a, b), progress=progress)


def _check_relays(k, what: str) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise BadParameter(what, k, "a whole number >= 0")
    return int(k)


def _relax(prev: np.ndarray, costs, rows: np.ndarray, out: np.ndarray, parent: np.ndarray,
           progress: Callable[[float], None] | None = None) -> None:
    """One min-plus layer, in place: out[v] = min(out[v], min_{u in rows} prev[u] + costs[u, v]).

    f_C is symmetric, so costs[u, v] is read as costs[v, u]: each block of v is a contiguous
    slab of rows reduced along its rows, several times faster than reducing down columns.
    `costs` is the (n, n) matrix, or a function (v0, v1, rows) -> costs[v0:v1, rows].
    """
    n = len(prev)
    if len(rows) == 0:
        return
    dense = not callable(costs) and len(rows) > n // 2
    pu = np.full(n, np.inf) if dense else prev[rows]
    if dense:
        pu[rows] = prev[rows]
    width = n if dense else len(rows)
    block = max(1, _RELAX_PAIRS // width)
    for v0 in range(0, n, block):
        v1 = min(n, v0 + block)
        if callable(costs):
            slab = costs(v0, v1, rows)
        else:
            slab = costs[v0:v1] if dense else costs[v0:v1][:, rows]
        b = slab + pu[None, :]
        arg = np.argmin(b, axis=1)
        best = b[np.arange(v1 - v0), arg]
        cur = out[v0:v1]
        better = best < cur * (1 - _TIE)
        cur[better] = best[better]
        parent[v0:v1][better] = arg[better] if dense else rows[arg[better]]
        if progress is not None:
            progress(v1 / n)
