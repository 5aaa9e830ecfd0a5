"""The HTML report of `sightlink-gs safety --report DIR`: one page with its pictures inline.

- the table of plans like Table 4.1 and the choice: one row per distinct plan, since plans
  whose queues hold the same activities simulate alike (`planning.safety.run.same_as`), the
  row naming the plans it stands for;
- what each variant changes, in the scenario's numbers;
- heatmaps per plan and queue (eq. 4.11), like Fig. 4.11, for the chosen plan and the first
  distinct plans (at most ``MAX_HEATMAP_PLANS``, so a large graph stays readable). Obstacles
  and the outside of the site are grey, not the colour of risk 1 that eq. 4.8 gives their cells;
- curves like Fig. 4.12: (a) time chart of the queues, (b) r_grid(t), (c) risk against the
  equipment count, (d) the speed-risk relation.
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from planning.safety.run import describe_variant, same_as  # noqa: E402
from planning.safety.scores import speed_risk  # noqa: E402

MAX_HEATMAP_PLANS = 6
#: obstacles and cells outside the site in the heatmaps
BLOCKED_COLOUR = "#9e9e9e"
MAX_CURVE_PLANS = 12


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _heatmaps(sc, r) -> str:
    qs = r.queue_results
    fig, axes = plt.subplots(1, len(qs), figsize=(4.2 * len(qs), 3.2), squeeze=False)
    x0, y0, x1, y1 = sc.boundary.bounds
    cmap = plt.get_cmap("RdYlGn_r").with_extremes(bad=BLOCKED_COLOUR)
    blocked = r.grid.blocked.reshape(r.grid.shape)
    for ax, q in zip(axes[0], qs):
        # eq. 4.8 sets R = 1 in blocked cells: shown as such, a wall would read as the riskiest place
        heat = np.ma.masked_array(q.heatmap, mask=blocked)
        im = ax.imshow(heat, origin="lower", extent=(x0, x0 + r.grid.nx * r.grid.size, y0, y0 + r.grid.ny * r.grid.size),
                       cmap=cmap, vmin=0, vmax=1)
        for poly in q.obstacles:
            xs, ys = poly.exterior.xy
            ax.fill(xs, ys, color=BLOCKED_COLOUR, ec="k", lw=0.8)
        ax.set_title(f"{r.name}: {'+'.join(q.activities)}", fontsize=9)
        ax.set_aspect("equal")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="r_agg (eq. 4.11); grey: obstacle or off site")
    return _png(fig)


def _curves(sc, results) -> str:
    orig = [r for r in results if r.feasible and r.variant == "original"][:MAX_CURVE_PLANS]
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5))
    a, b, c, d = ax.ravel()
    dt = sc.safety.dt
    for i, r in enumerate(orig):
        for q in r.queue_results:
            a.barh(i, q.steps * dt, left=q.start_step * dt, edgecolor="k", alpha=0.6)
            a.text(q.start_step * dt + q.steps * dt / 2, i, "+".join(q.activities), ha="center", va="center", fontsize=7)
        t = np.arange(len(r.r_series)) * dt
        b.plot(t, r.r_series, lw=1, label=r.name)
    a.set_yticks(range(len(orig)), [r.name for r in orig])
    a.set_xlabel("time (s)")
    a.set_title("(a) queues of each plan")
    b.set_xlabel("time (s)")
    b.set_ylabel("r_grid(t)")
    b.set_title("(b) risk over time")
    if orig:
        b.legend(fontsize=7)
    by = {(r.plan, r.variant): r for r in results if r.feasible}
    for r in orig:
        more = by.get((r.plan, "resources"))
        if more:
            c.plot([1, sc.variants.resource_factor], [r.risk, more.risk], marker="o", label=r.plan)
    c.set_xlabel("equipment count factor")
    c.set_ylabel("r_pi")
    c.set_title("(c) risk against resources")
    steps = sc.variants.speed_steps
    mult = [1 + k * (sc.variants.speed_factor - 1) / steps for k in range(steps + 1)]
    for r in orig:
        d.plot([100 * (m - 1) for m in mult], speed_risk(r.risk, mult, sc.variants.xi), marker=".", label=r.plan)
    d.set_xlabel("speed increase (%)")
    d.set_ylabel("r_pi")
    d.set_title("(d) speed-risk relation")
    for axis in (c, d):
        if orig:
            axis.legend(fontsize=7)
    fig.tight_layout()
    return _png(fig)


def _fmt(v) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4g}"


def write_report(directory: Path, sc, results, choice) -> Path:
    """Write DIR/report.html and return its path."""
    directory.mkdir(parents=True, exist_ok=True)
    scores = {p.plan: p for p in choice.plans} if choice else {}
    same = same_as(results)
    alike: dict[str, list[str]] = {}
    for r in results:
        alike.setdefault(same[r.name] or r.name, []).append(r.name)
    distinct = [r for r in results if same[r.name] is None]
    selected = next((rep for rep, names in alike.items() if choice and choice.selected in names), None)
    rows = []
    for r in distinct:
        p = scores.get(r.name)
        dom = ("dominated by " + ", ".join(p.dominated_by) if p.dominated_by else "not dominated") if p else r.reason
        sel = ' style="background:#cfc"' if r.name == selected else ""
        names = alike[r.name]
        label = html.escape(names[0]) + (f" <small>(= {html.escape(', '.join(names[1:]))})</small>" if names[1:] else "")
        rows.append(f"<tr{sel}><td>{label}</td><td>{html.escape(r.variant)}</td>"
                    f"<td>{html.escape(' | '.join('+'.join(q) for q in r.queues))}</td>"
                    f"<td>{_fmt(r.cost)}</td><td>{_fmt(r.risk)}</td><td>{_fmt(r.mean_risk)}</td><td>{_fmt(r.std_risk)}</td>"
                    f"<td>{_fmt(r.duration)}</td><td>{_fmt(p.distance) if p else ''}</td><td>{html.escape(dom)}</td></tr>")
    kinds = list(dict.fromkeys(r.variant for r in results))
    variants = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(describe_variant(sc, k))}</td></tr>" for k in kinds)
    shown = [r for r in distinct if r.name == selected]
    shown += [r for r in distinct if r.feasible and r not in shown][: MAX_HEATMAP_PLANS - len(shown)]
    maps = "".join(f'<h3>{html.escape(" = ".join(alike[r.name]))}</h3><img src="{_heatmaps(sc, r)}">' for r in shown)
    summary = (f"<p>Selected plan: <b>{html.escape(choice.selected)}</b>; Φ = {choice.phi:.4g} "
               f"(normalised {choice.phi_normalised:.3f}); non-dominated: {html.escape(', '.join(choice.non_dominated))}; "
               f"candidates: {html.escape(', '.join(choice.candidates))}</p>") if choice else "<p>No feasible plan.</p>"
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>Safety report: {html.escape(sc.name)}</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #aaa;padding:2px 6px;font-size:90%}}</style>
</head><body><h1>Construction safety: {html.escape(sc.name)}</h1><p>{html.escape(sc.description)}</p>{summary}
<h2>Plans (Table 4.1)</h2><p>One row per distinct plan: plans whose queues hold the same activities simulate alike
and share a row (=).</p><table><tr><th>plan</th><th>variant</th><th>queues</th><th>cost L</th><th>r_π</th><th>μ</th><th>σ</th>
<th>T (s)</th><th>distance</th><th>domination</th></tr>{''.join(rows)}</table>
<h2>Variants (§4.11.5)</h2><table><tr><th>variant</th><th>what it changes</th></tr>{variants}</table>
<h2>Curves (Fig. 4.12)</h2><img src="{_curves(sc, results)}">
<h2>Heatmaps per plan and queue (Fig. 4.11)</h2>{maps}</body></html>"""
    out = directory / "report.html"
    out.write_text(page, encoding="utf-8")
    return out
