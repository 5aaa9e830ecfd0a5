"""A mission's pictures and trace files: trajectories with the validity timeline, the CSV of true positions."""

from __future__ import annotations

import numpy as np

from planning.world import World
from sim.mission.report import MissionReport


def write_trace(path: str, report: MissionReport) -> None:
    """CSV t,kind,id,x,y of the true positions at every trace instant."""
    from sim.mobility import write_trace as write_rows

    ids = [("vehicle", v) for v in report.vehicle_ids] + [("unit", u) for u in report.unit_ids]
    rows = [(float(t), kind, ident, float(report.trace[k, j, 0]), float(report.trace[k, j, 1]))
            for k, t in enumerate(report.truth.times) for j, (kind, ident) in enumerate(ids)
            if np.isfinite(report.trace[k, j]).all()]
    write_rows(path, rows)


def draw(path: str, world: World, report: MissionReport) -> str:
    """Trajectories, and the validity timeline: truth against the fleet's published verdict."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from groundstation import plot

    fig, ax = plot.figure(world, f"{world.name}: mission (seed {report.seed}, policy {report.policy}): network "
                                 f"valid {100 * report.valid_fraction:.0f} % of the time")
    n = len(report.vehicle_ids)
    for j, v in enumerate(report.vehicle_ids):
        xy = report.trace[:, j]
        ax.plot(xy[:, 0], xy[:, 1], lw=2, zorder=5, label=f"rover {v}")
    for j, u in enumerate(report.unit_ids):
        xy = report.trace[:, n + j]
        ax.plot(xy[:, 0], xy[:, 1], lw=0.8, ls=":", c="#555555", zorder=4)
        end = xy[np.isfinite(xy).all(axis=1)]
        if len(end):  # where each unit ended, with its id: which unit strayed is readable
            ax.scatter(*end[-1], marker="X", s=40, c="#555555", zorder=6, label="units at the end" if j == 0 else None)
            ax.annotate(str(u), end[-1], textcoords="offset points", xytext=(4, 4), fontsize=7, zorder=7)
    for j, v in enumerate(report.vehicle_ids):
        end = report.trace[:, j][np.isfinite(report.trace[:, j]).all(axis=1)]
        if len(end):
            ax.scatter(*end[-1], marker="s", s=30, facecolors="none", edgecolors="k", zorder=6,
                       label="rovers at the end" if j == 0 else None)
    plot.points(ax, report.trace[0, :n], "relay", label="rovers at start")
    if report.unit_ids:
        plot.points(ax, report.trace[0, n:], "unit", label="units at start")
        for j, u in enumerate(report.unit_ids):
            if np.isfinite(report.trace[0, n + j]).all():
                ax.annotate(str(u), report.trace[0, n + j], textcoords="offset points", xytext=(4, -9), fontsize=6,
                            color="#777777", zorder=7)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=4, fontsize=8)
    fig.set_size_inches(fig.get_size_inches()[0], fig.get_size_inches()[1] * 1.25)
    fig.subplots_adjust(bottom=0.3)
    timeline = fig.add_axes([0.12, 0.05, 0.78, 0.08])
    t = report.truth.times
    timeline.step(t, report.truth.valid.astype(float), where="post", c="#2ca02c", label="truth")
    timeline.step(t, report.fleet + 0.03, where="post", c="#1f77b4", ls="--", label="fleet")
    for d in report.drives:  # repair drives: green when they restored their unit's sight, red when not
        timeline.axvspan(d.start, max(d.end, d.start + 0.5), color="#2ca02c" if d.succeeded else "#d62728", alpha=0.25)
    timeline.set_yticks([0, 1], ["invalid", "valid"], fontsize=7)
    timeline.set_xlabel("simulated time, s", fontsize=7)
    timeline.legend(fontsize=6, loc="lower right")
    out = plot.save(fig, path)
    plt.close(fig)
    return out
