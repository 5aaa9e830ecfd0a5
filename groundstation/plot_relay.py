"""Pictures of relay chains and trees (like the dissertation's Fig. 2.4–2.6).

World, grid nodes (small dots), the shadow region (nodes the relays cannot serve, eq. 2.8,
as red crosses), links coloured by their cost, operator, units and relays.
"""

from __future__ import annotations

import numpy as np

from groundstation.plot import figure, points, save


def plot_relays(path, world, grid_points: np.ndarray, shadow: np.ndarray, result, units, model) -> str:
    """Draw a :class:`~planning.relaymap.Chain` or :class:`~planning.relaytree.Tree`; returns the path."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm, Normalize

    kind = "tree" if hasattr(result, "edges") else "chain"
    title = (f"{world.name}: relay {kind}, {result.relays_used} of at most {result.max_relays} relays, "
             f"model {model.kind}")
    if result.feasible:
        title += f", cost {result.cost:.4g}"
    else:
        title += " — infeasible"
    fig, ax = figure(world, title)
    P = np.asarray(grid_points, dtype=float).reshape(-1, 2)
    ax.scatter(P[:, 0], P[:, 1], s=3, c="#b0b0b0", zorder=1, label=f"grid ({len(P)} nodes)")
    if len(shadow):
        S = P[np.asarray(shadow, dtype=np.int64)]
        ax.scatter(S[:, 0], S[:, 1], s=10, marker="x", c="#e377c2", linewidths=0.8, zorder=2,
                   label=f"shadow region for {result.max_relays} relays ({len(S)})")
    if result.feasible and len(result.links):
        c = np.asarray(result.link_costs, dtype=float)
        pos = c[c > 0]
        norm = (LogNorm(pos.min(), max(pos.max(), pos.min() * 1.0001)) if len(pos) and pos.max() / pos.min() > 20
                else Normalize(0, max(c.max(), 1e-12)))
        lc = LineCollection(result.links, cmap="viridis", norm=norm, linewidths=2.5, zorder=5)
        lc.set_array(np.where(c > 0, c, norm.vmin if hasattr(norm, "vmin") else 0))
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, shrink=0.7, label="link cost f_C")
    points(ax, [result.operator], "operator")
    points(ax, units, "unit", annotate=len(units) > 1)
    points(ax, result.relays, "relay", annotate=True)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, fontsize=7, frameon=False)
    plt.tight_layout()
    return save(fig, path)
