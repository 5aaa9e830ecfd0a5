"""A mission's report: the figures (`MissionReport`, its `--json`) and the table it prints."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.mission.truth import Truth
from sim.mission.watch import Records


@dataclass(frozen=True)
class MissionReport:
    world: str
    seed: int
    duration_s: float
    vehicles: int
    units: int
    transport: str
    sensing: str
    repair: bool
    range: float | None
    valid_fraction: float
    protocol_agreement: float | None
    disconnections: int
    detection_delay_s: dict
    repair_time_s: dict
    repairs: dict
    messages: dict
    daemons: list
    success: bool
    # not in --json: for the tests, the plot, the recording
    wall_s: float = 0.0
    problems: tuple[str, ...] = ()
    truth: Truth | None = field(default=None, repr=False)
    fleet: np.ndarray | None = field(default=None, repr=False)
    trace: np.ndarray | None = field(default=None, repr=False)  # (T, n + m, 2)
    records: Records | None = field(default=None, repr=False)
    vehicle_ids: tuple[int, ...] = ()
    unit_ids: tuple[int, ...] = ()

    JSON_KEYS = ("world", "seed", "duration_s", "vehicles", "units", "transport", "sensing", "repair", "range",
                 "valid_fraction", "protocol_agreement", "disconnections", "detection_delay_s", "repair_time_s",
                 "repairs", "messages", "daemons", "success")

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.JSON_KEYS}

    def reports(self) -> list[tuple[float, int, bool]]:
        """(t, rover, valid) of every validity report received."""
        return [(t, who, bool(r.valid)) for t, who, r in (self.records.reports if self.records else [])]


def _fmt(q: dict) -> str:
    if q["median"] is None:
        return "none"
    return f"median {q['median']:.1f} s, p95 {q['p95']:.1f} s"


def table(r: MissionReport) -> str:
    lines = [f"mission on '{r.world}' (seed {r.seed}): {r.vehicles} rovers, {r.units} units, {r.duration_s:g} s "
             f"simulated, transport {r.transport}, sensing {r.sensing}, repair {'on' if r.repair else 'off'}, "
             f"range {'unlimited' if r.range is None else f'{r.range:g} m'}",
             f"  network valid (truth)      {100 * r.valid_fraction:.1f} % of the time",
             "  fleet agrees with truth    " + ("no report received" if r.protocol_agreement is None
                                               else f"{100 * r.protocol_agreement:.1f} % of the time"),
             f"  disconnections             {r.disconnections}",
             f"  detection delay            {_fmt(r.detection_delay_s)}",
             f"  repair time                {_fmt(r.repair_time_s)}",
             f"  repairs                    {r.repairs['tried']} tried, {r.repairs['succeeded']} succeeded, "
             f"{r.repairs['to_ground_station']} to the ground station"]
    for name, m in r.messages.items():
        lines.append(f"  messages over {name:<12} {m['count']} ({m['bytes'] / 1024:.1f} KiB)")
    lines.append("  daemons (CPU s, peak MiB): " + ", ".join(
        f"{d['name']} {d['cpu_s']:.1f}/{d['max_rss_mb']:.0f}" for d in r.daemons))
    for p in r.problems:
        lines.append(f"  problem: {p}")
    lines.append(f"  wall time {r.wall_s:.1f} s")
    lines.append("MISSION OK" if r.success else "MISSION FAILED")
    return "\n".join(lines)
