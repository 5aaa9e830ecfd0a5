"""Struck-by risk scores and the choice of a plan (dissertation §4.9-4.10, eq. 4.7-4.16).

Risk (§4.9)
    The site's bounding rectangle is cut into square cells g_i of side ``grid``. At every
    time point t of T = {0, Δt, 2Δt, ...}

    - eq. 4.7: R(g_i, t) = Σ_{activities in Q_t} Σ_{equipment B_k} α / (d(g_i, B_k(t)) + β),
      d the Euclidean distance from the cell centre to the body's footprint (0 inside it);
    - eq. 4.8: R = 1 in cells whose centre lies in a static obstacle, outside the site, or
      inside a body. Elsewhere R is capped at 1 as well, so that no cell is riskier than
      an occupied one and R stays in [0, 1] as eq. 4.6 asks;
    - eq. 4.9: r_grid(t) = mean over the cells of R(g_i, t);
    - eq. 4.10: r_π = mean over T of [r_grid(t) + Σ_{i<j} 1 / d(B_i, B_j)] over the pairs of
      equipment on site. The pair distance is floored at β (bodies never overlap, but they
      may touch) so the term stays finite;
    - eq. 4.11: r_agg(g_i) = mean of R(g_i, t) over an interval (here: over each queue),
      the heatmap of Fig. 4.11. The sum is divided by the number of time points, i.e.
      (t_f - t_i) counted in steps of Δt.

Choice (§4.10)
    Y = (L, r, μ, σ, T) per plan (eq. 4.13, μ and σ the mean and standard deviation of
    r_grid when they are given); Y^min the component-wise minimum (4.14); π_i dominates π_j
    when it is nowhere worse and somewhere better (Pareto); Y^norm = Y / Y^min (4.15); the
    chosen plan (4.16) is the non-dominated one closest to (1, ..., 1) in the d-norm among
    those whose risk is below Φ. Table 4.1's Φ = 1.19 is the median normalised risk of its
    seven non-dominated plans (the median over all twelve would be 1.21 and would admit
    π_23), so Φ here is the median risk of the non-dominated plans. If no plan is below Φ
    (one non-dominated plan, or ties) every non-dominated plan is a candidate. A component
    whose minimum is not positive is normalised as 1 + (v - min) / (max - min) instead.

Complexity: O(P² · k) for P plans and k objectives (the dominance test); the risk grid
is O(|T| · cells · bodies), vectorised over cells and bodies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planning.errors import BadParameter, SightlinkError, TooLarge

__all__ = ["Choice", "Figures", "PlanScore", "cell_risk", "choose_plan", "dominates", "pair_term", "risk_grid",
           "speed_risk"]

OBJECTIVES = ("cost", "risk", "mean_risk", "std_risk", "duration")


# ------------------------------------------------------------------ risk over the grid
@dataclass(frozen=True)
class RiskGrid:
    """Cell centres of the site's bounding rectangle, row-major (ny, nx)."""

    x0: float
    y0: float
    size: float
    nx: int
    ny: int
    centres: np.ndarray  # (ny*nx, 2)
    blocked: np.ndarray  # (ny*nx,) bool: outside the boundary or in a static obstacle (eq. 4.8)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)


def risk_grid(bounds: tuple[float, float, float, float], size: float, blocked_fn,
              max_cells: int = 250_000) -> RiskGrid:
    """The decomposition of §4.9: squares of side ``size`` over ``bounds``.

    ``blocked_fn(points) -> bool array`` says which cell centres are in an obstacle.
    """
    if not (size > 0 and math.isfinite(size)):
        raise BadParameter("grid", size, "a positive number of metres")
    x0, y0, x1, y1 = bounds
    nx, ny = max(1, math.ceil((x1 - x0) / size)), max(1, math.ceil((y1 - y0) / size))
    if nx * ny > max_cells:
        raise TooLarge("grid cells", nx * ny, max_cells, parameter="max_cells", hint="use a coarser grid")
    xs = x0 + (np.arange(nx) + 0.5) * size
    ys = y0 + (np.arange(ny) + 0.5) * size
    cx, cy = np.meshgrid(xs, ys)
    centres = np.c_[cx.ravel(), cy.ravel()]
    return RiskGrid(x0, y0, size, nx, ny, centres, np.asarray(blocked_fn(centres), bool))


def cell_risk(distances: np.ndarray, alpha: float, beta: float, inside: np.ndarray | None = None) -> np.ndarray:
    """Eq. 4.7-4.8 at one time: ``distances`` (cells, bodies) to the equipment on site.

    Returns R (cells,), capped at 1, and 1 where ``inside`` (a blocked cell or one inside a body).
    """
    d = np.asarray(distances, float)
    r = (alpha / (d + beta)).sum(axis=1) if d.shape[1] else np.zeros(d.shape[0])
    r = np.minimum(r, 1.0)
    if d.shape[1]:
        r[(d <= 0).any(axis=1)] = 1.0
    if inside is not None:
        r[inside] = 1.0
    return r


def pair_term(pair_distances: np.ndarray, beta: float) -> float:
    """Σ_{i<j} 1 / d(B_i, B_j) of eq. 4.10 over the pairs on site (distances floored at β)."""
    d = np.asarray(pair_distances, float)
    return float((1.0 / np.maximum(d, beta)).sum()) if d.size else 0.0


def speed_risk(risk: float, speeds: Sequence[float], xi: float) -> list[float]:
    """§4.11's speed-risk relation r^n = r^{n-1} + ξ ((s + Δs) / s)^4 along a speed sequence.

    ``speeds`` = (s_0, s_1, ...): each step from s_{n-1} to s_n = s_{n-1} + Δs adds
    ξ (s_n / s_{n-1})^4 ([ECA04]'s power model). Returns [r^0 = risk, r^1, ...].
    """
    out = [float(risk)]
    for a, b in zip(speeds[:-1], speeds[1:]):
        if not (a > 0 and b > 0):
            raise BadParameter("speed", a if a <= 0 else b, "positive")
        out.append(out[-1] + xi * (b / a) ** 4)
    return out


# ------------------------------------------------------------------ plan choice
@dataclass(frozen=True)
class Figures:
    """One plan's objectives as the user has them (a CSV row, or a simulated plan)."""

    plan: str
    cost: float
    risk: float
    duration: float
    mean_risk: float | None = None
    std_risk: float | None = None

    def values(self, names: Sequence[str]) -> tuple[float, ...]:
        return tuple(float(getattr(self, n)) for n in names)


@dataclass(frozen=True)
class PlanScore:
    plan: str
    values: dict[str, float]
    normalised: dict[str, float]
    dominated_by: tuple[str, ...]  # every plan that dominates this one, in input order
    distance: float  # ||Y^norm - (1, ..., 1)||_d


@dataclass(frozen=True)
class Choice:
    """The selection of eq. 4.16."""

    selected: str | None
    phi: float  # Φ in risk units (the median risk of the non-dominated plans)
    phi_normalised: float
    objectives: tuple[str, ...]
    minimum: dict[str, float]  # Y^min (eq. 4.14)
    non_dominated: tuple[str, ...]
    candidates: tuple[str, ...]
    plans: tuple[PlanScore, ...]

    def as_dict(self) -> dict:
        return {
            "selected": self.selected, "phi": self.phi, "phi_normalised": self.phi_normalised,
            "objectives": list(self.objectives), "minimum": self.minimum,
            "non_dominated": list(self.non_dominated), "candidates": list(self.candidates),
            "plans": [{"plan": p.plan, **p.values, "normalised": p.normalised,
                       "dominated_by": list(p.dominated_by), "distance": p.distance} for p in self.plans],
        }


def dominates(a: Sequence[float], b: Sequence[float]) -> bool:
    """a ≺ b: a is nowhere worse than b and better somewhere (all objectives minimised)."""
    return all(x <= y for x, y in zip(a, b)) and any(x < y for x, y in zip(a, b))


def _normalise(column: np.ndarray) -> np.ndarray:
    lo, hi = float(column.min()), float(column.max())
    if lo > 0:
        return column / lo
    return 1.0 + (column - lo) / (hi - lo) if hi > lo else np.ones_like(column)


def choose_plan(figures: Sequence[Figures], d: float = 2.0) -> Choice:
    """Eq. 4.13-4.16 over the plans' figures; mean and std risk join when every plan has them."""
    if not figures:
        raise SightlinkError("no plans to choose from")
    if not d >= 1:
        raise BadParameter("d", d, ">= 1")
    names = [f.plan for f in figures]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise SightlinkError(f"plan {dup!r} appears twice")
    objectives = ["cost", "risk"]
    if all(f.mean_risk is not None and f.std_risk is not None for f in figures):
        objectives += ["mean_risk", "std_risk"]
    objectives.append("duration")
    Y = np.array([f.values(objectives) for f in figures], float)
    if not np.isfinite(Y).all():
        bad = figures[int(np.flatnonzero(~np.isfinite(Y).all(axis=1))[0])].plan
        raise SightlinkError(f"plan {bad!r}: objectives must be finite numbers")
    norm = np.column_stack([_normalise(Y[:, k]) for k in range(Y.shape[1])])
    dist = (np.abs(norm - 1.0) ** d).sum(axis=1) ** (1.0 / d)
    dominated_by = [tuple(names[i] for i in range(len(Y)) if i != j and dominates(Y[i], Y[j]))
                    for j in range(len(Y))]
    front = [j for j in range(len(Y)) if not dominated_by[j]]
    ri = objectives.index("risk")
    phi = float(np.median(Y[front, ri]))
    phi_n = float(np.median(norm[front, ri]))
    cand = [j for j in front if Y[j, ri] < phi] or front
    best = min(cand, key=lambda j: (dist[j], j))
    minimum = dict(zip(objectives, Y.min(axis=0).tolist()))
    plans = tuple(PlanScore(names[j], dict(zip(objectives, Y[j].tolist())),
                            dict(zip(objectives, norm[j].tolist())), dominated_by[j], float(dist[j]))
                  for j in range(len(Y)))
    return Choice(names[best], phi, phi_n, tuple(objectives), minimum, tuple(names[j] for j in front),
                  tuple(names[j] for j in cand), plans)
