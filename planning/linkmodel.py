"""Link cost models: the communication cost f_C between two points (dissertation §2.3.1).

Problem: given a world and point pairs (a_k, b_k), return the cost of the radio link a_k–b_k,
or `inf` where no link exists. Three models, one interface (:class:`LinkModel`):

``los``
    f_C = α·d² when a sees b (closed segment in free space) and d < range; no link otherwise.
    This is f_F of eq. (2.1) with f_O = ∞ for a blocked segment.
``radio``
    f_C = α·d² + γ·|ab ∩ O| when d < range (eq. 2.1–2.3 with the dissertation's simple
    weighted obstacle crossing f_O = γ·(length of the segment inside obstacle interiors)).
``logdistance``
    Not in the dissertation: log-distance path loss in dB,

        L(d) = PL0 + 10·n·log10(max(d, d0) / d0) + Σ_i a_i·ℓ_i,

    where ℓ_i is the length of the segment inside obstacle i and a_i its attenuation in dB/m
    (the obstacle's GeoJSON property ``attenuation_db_per_m``; default 1.0 dB/m, between the
    ≈0.5 dB/m of light timber or glass buildings and the ≈2 dB/m of concrete at 2.4 GHz).
    Distances below d0 are clamped to d0 (the far-field formula has no meaning there, and the
    clamp keeps every loss ≥ PL0 > 0). The link budget is
    B = tx_power_dbm + antenna_gain_db − sensitivity_dbm; a link exists iff L ≤ B (and d < range).

    The cost is the *linear* loss relative to the budget, f_C = 10^((L − B)/10) ∈ (0, 1]:
    1 is a link at the edge of its budget. Linear, not dB, because sums along a chain
    (eq. 2.4) and a tree (eq. 2.5) must mean something: for a chain of amplifying relays the
    end-to-end SNR obeys 1/SNR ≈ Σ_i 1/SNR_i, and 1/SNR_i ∝ 10^(L_i/10), so the sum of costs
    is the chain's inverse SNR margin. A sum of dB would be the product of the hops' losses,
    which no relay chain experiences. With n = 2 and no obstacles the cost is ∝ d², the
    dissertation's f_F, up to scale.

Complexity: O(N) pairs for `los` with the per-origin visibility of
:func:`planning.visibility.visible`, O(N·E) for the obstacle-length models (E world edges).
Every function is vectorised over pairs; :func:`cost_matrix` chunks all pairs of two point
sets so that memory stays bounded.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from planning.errors import BadParameter, SightlinkError

if TYPE_CHECKING:
    from planning.world import World

MODELS = ("los", "radio", "logdistance")

#: default obstacle attenuation of the `logdistance` model when a feature has no property
DEFAULT_ATTENUATION_DB_PER_M = 1.0

#: pairs per vectorised block in :func:`cost_matrix` (bounds the temporary arrays)
_BLOCK_PAIRS = 1 << 20


@dataclass(frozen=True)
class LinkModel:
    """Parameters of a link cost model; see the module docstring for the formulas.

    `range` is the distance threshold d^th of eq. (2.1): a link needs d < range (None: no cap).
    """

    kind: str = "los"
    alpha: float = 1.0
    gamma: float = 10.0
    range: float | None = None
    # logdistance only
    pl0_db: float = 40.0
    d0: float = 1.0
    exponent: float = 2.5
    tx_power_dbm: float = 20.0
    antenna_gain_db: float = 4.0
    sensitivity_dbm: float = -100.0
    attenuation_db_per_m: float = DEFAULT_ATTENUATION_DB_PER_M

    def __post_init__(self) -> None:
        if self.kind not in MODELS:
            raise BadParameter("kind", self.kind, f"one of {', '.join(MODELS)}")
        for name in ("alpha", "gamma", "pl0_db", "d0", "exponent", "tx_power_dbm", "antenna_gain_db",
                     "sensitivity_dbm", "attenuation_db_per_m"):
            if not math.isfinite(getattr(self, name)):
                raise BadParameter(name, getattr(self, name), "a finite number")
        if self.alpha <= 0:
            raise BadParameter("alpha", self.alpha, "> 0")
        if self.gamma < 0:
            raise BadParameter("gamma", self.gamma, ">= 0")
        if self.range is not None and not (self.range > 0 and math.isfinite(self.range)):
            raise BadParameter("range", self.range, "a finite number > 0")
        for name, low in (("d0", "> 0"), ("exponent", "> 0"), ("attenuation_db_per_m", ">= 0")):
            v = getattr(self, name)
            if not (v > 0 if low == "> 0" else v >= 0):
                raise BadParameter(name, v, low)
        if self.kind == "logdistance" and self.pl0_db <= 0:
            raise BadParameter("pl0_db", self.pl0_db, "> 0 dB")

    @property
    def budget_db(self) -> float:
        """Largest path loss a link may have (logdistance): tx power + gains − sensitivity."""
        return self.tx_power_dbm + self.antenna_gain_db - self.sensitivity_dbm

    def params(self) -> dict:
        """The parameters that matter for this kind, as plain JSON values."""
        keys = ["kind", "range"] + {
            "los": ["alpha"],
            "radio": ["alpha", "gamma"],
            "logdistance": ["pl0_db", "d0", "exponent", "tx_power_dbm", "antenna_gain_db",
                            "sensitivity_dbm", "attenuation_db_per_m"],
        }[self.kind]
        return {k: getattr(self, k) for k in keys}

    def free_cost(self, d: np.ndarray) -> np.ndarray:
        """f_C of a segment of length d with no obstacle on it: a lower bound of every f_C
        of that length (obstacles only add loss), exact for a clear line of sight."""
        d = np.asarray(d, dtype=float)
        if self.kind == "logdistance":
            loss = self.pl0_db + 10.0 * self.exponent * np.log10(np.maximum(d, self.d0) / self.d0)
            cost = np.where(loss <= self.budget_db, 10.0 ** ((loss - self.budget_db) / 10.0), np.inf)
        else:
            cost = self.alpha * d * d
        if self.range is not None:
            cost = np.where(d < self.range, cost, np.inf)
        return cost

    @classmethod
    def from_params(cls, params: dict) -> "LinkModel":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in params.items() if k in known})


def obstacle_attenuation(world: World, model: LinkModel) -> np.ndarray:
    """(n_obstacles,) attenuation in dB/m of each obstacle (its property, else the default)."""
    out = np.full(len(world.obstacles), float(model.attenuation_db_per_m))
    for i, props in enumerate(world.obstacle_properties):
        value = props.get("attenuation_db_per_m") if isinstance(props, dict) else None
        if value is not None:
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise SightlinkError(f"obstacle {i}: attenuation_db_per_m must be a number, got {value!r}") from None
            if not (math.isfinite(v) and v >= 0):
                raise SightlinkError(f"obstacle {i}: attenuation_db_per_m must be finite and >= 0, got {v}")
            out[i] = v
    return out


def path_loss_db(world: World, model: LinkModel, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(N,) log-distance path loss in dB of segments A[k]–B[k], obstacles included."""
    from planning.obstruction import blocked_length_by_obstacle

    A = np.asarray(A, dtype=float).reshape(-1, 2)
    B = np.asarray(B, dtype=float).reshape(-1, 2)
    d = np.hypot(*(B - A).T)
    loss = model.pl0_db + 10.0 * model.exponent * np.log10(np.maximum(d, model.d0) / model.d0)
    if len(world.obstacles) and len(A):
        lengths = blocked_length_by_obstacle(world, A, B)
        loss = loss + lengths @ obstacle_attenuation(world, model)
    return loss


def link_costs(world: World, model: LinkModel, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(N,) f_C of the segments A[k]–B[k]; `inf` where the model allows no link.

    Both ends are expected in free space (callers check with `require_free`).
    """
    from planning.obstruction import blocked_length
    from planning.visibility import visible_pairs

    A = np.asarray(A, dtype=float).reshape(-1, 2)
    B = np.asarray(B, dtype=float).reshape(-1, 2)
    if len(A) != len(B):
        raise ValueError("link_costs needs as many points in A as in B")
    d = np.hypot(*(B - A).T)
    ok = d < model.range if model.range is not None else np.ones(len(d), bool)
    if model.kind == "los":
        cost = model.alpha * d * d
        if ok.any():
            idx = np.flatnonzero(ok)
            ok[idx] = visible_pairs(world, A[idx], B[idx])
    elif model.kind == "radio":
        cost = model.alpha * d * d
        if len(world.obstacles) and model.gamma > 0 and ok.any():
            idx = np.flatnonzero(ok)
            cost[idx] += model.gamma * blocked_length(world, A[idx], B[idx])
    else:
        cost = np.full(len(d), np.inf)
        if ok.any():
            idx = np.flatnonzero(ok)
            loss = path_loss_db(world, model, A[idx], B[idx])
            budget = model.budget_db
            ok[idx] = loss <= budget
            cost[idx] = 10.0 ** ((loss - budget) / 10.0)
    return np.where(ok, cost, np.inf)


def link_costs_from(world: World, model: LinkModel, p: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(M,) f_C(p, Q[j]) from one point to many; for `los` one visibility structure of p."""
    p = np.asarray(p, dtype=float).reshape(2)
    Q = np.asarray(Q, dtype=float).reshape(-1, 2)
    if model.kind != "los":
        return link_costs(world, model, np.broadcast_to(p, Q.shape), Q)
    return cost_matrix(world, model, p[None], Q)[0]


def cost_matrix(
    world: World,
    model: LinkModel,
    P: np.ndarray,
    Q: np.ndarray | None = None,
    progress: Callable[[float], None] | None = None,
) -> np.ndarray:
    """(len P, len Q) matrix of f_C(P[i], Q[j]); `Q=None` means Q = P (symmetric, diagonal inf).

    For `los` the visibility of whole row blocks is asked at once with
    :func:`planning.visibility.visible` (one angular structure per origin); the other models
    evaluate blocks of pairs. With Q = P only the upper triangle is computed (f_C is
    symmetric).
    `progress`, if given, is called with the finished fraction in [0, 1].
    """
    from planning.visibility import visible

    P = np.asarray(P, dtype=float).reshape(-1, 2)
    symmetric = Q is None
    Q = P if symmetric else np.asarray(Q, dtype=float).reshape(-1, 2)
    n, m = len(P), len(Q)
    out = np.empty((n, m))  # every entry is written below; filling first would touch n² twice
    if n == 0 or m == 0:
        return out
    rows = max(1, _BLOCK_PAIRS // m)
    if symmetric:  # thin row blocks: the triangle, not the square, gets computed
        rows = min(rows, 64)
    total = n * (n + 1) / 2 if symmetric else float(n * m)
    done = 0.0
    for i0 in range(0, n, rows):
        i1 = min(n, i0 + rows)
        j0 = i0 if symmetric else 0  # upper triangle (and its diagonal block) only
        Pi, Qj = P[i0:i1], Q[j0:]
        if model.kind == "los":
            diff = Pi[:, None, :] - Qj[None, :, :]
            d2 = np.einsum("ijk,ijk->ij", diff, diff)
            ok = visible(world, Pi, Qj)
            if model.range is not None:
                ok &= d2 < model.range * model.range
            block = np.where(ok, model.alpha * d2, np.inf)
        else:
            ii, jj = np.meshgrid(np.arange(len(Pi)), np.arange(len(Qj)), indexing="ij")
            block = link_costs(world, model, Pi[ii.ravel()], Qj[jj.ravel()]).reshape(len(Pi), len(Qj))
        out[i0:i1, j0:] = block
        done += (i1 - i0) * (m - j0) if not symmetric else (i1 - i0) * (n - i0) - (i1 - i0) ** 2 / 2
        if progress is not None:
            progress(min(1.0, done / total))
    if symmetric:  # mirror the upper triangle block by block (no n²-sized index arrays)
        for i0 in range(0, n, rows):
            i1 = min(n, i0 + rows)
            out[i0:i1, :i0] = out[:i0, i0:i1].T
            diag = out[i0:i1, i0:i1]
            low = np.tril_indices(i1 - i0, -1)
            diag[low] = diag.T[low]
        np.fill_diagonal(out, np.inf)  # a relay never links to itself
    return out
