"""A mission's report: the figures (`MissionReport`, its `--json`) and the table it prints.

Two verdicts, never one: the daemons' health (every process stayed up and exited cleanly) and
the network's outcome (`network_verdict`: "kept" — valid at every instant; "restored" — every
disconnection ended before the mission did; "not kept" — the mission ended disconnected). The
table's last line states both, and says "MISSION SUCCEEDED" only when the daemons stayed up and
the network was kept or restored (and, with `required_valid`, valid at least that share of the
time).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.mission.truth import Truth
from sim.mission.watch import Records


def network_verdict(valid: np.ndarray) -> str:
    """"kept" (valid throughout), "restored" (valid at the end), "not kept" (invalid at the end or unknown)."""
    v = np.asarray(valid, bool)
    if len(v) and v.all():
        return "kept"
    return "restored" if len(v) and v[-1] else "not kept"


@dataclass(frozen=True)
class MissionReport:
    world: str
    seed: int
    duration_s: float
    vehicles: int
    units: int
    transport: str
    sensing: str
    policy: str
    range: float | None
    valid_fraction: float
    bound: float | None
    network: str
    protocol_agreement: float | None
    disconnections: int
    episodes: list
    detection_delay_s: dict
    repair_time_s: dict
    repairs: dict
    unit_outages: dict
    messages: dict
    daemons: list
    daemons_ok: bool
    required_valid: float | None = None
    #: rover-instants at which a rover's latest verdict said valid while the truth had been invalid
    #: for longer than 2 s ({"instants", "judged", "by_rover"}; issue 19's fault rule)
    stale_valid: dict = field(default_factory=lambda: {"instants": 0, "judged": 0, "by_rover": {}})
    # not in --json: for the tests, the plot, the recording
    wall_s: float = 0.0
    problems: tuple[str, ...] = ()
    truth: Truth | None = field(default=None, repr=False)
    fleet: np.ndarray | None = field(default=None, repr=False)
    trace: np.ndarray | None = field(default=None, repr=False)  # (T, n + m, 2)
    records: Records | None = field(default=None, repr=False)
    vehicle_ids: tuple[int, ...] = ()
    unit_ids: tuple[int, ...] = ()
    drives: tuple = ()  # sim.mission.outcomes.Drive, each judged

    JSON_KEYS = ("world", "seed", "duration_s", "vehicles", "units", "transport", "sensing", "policy", "repair",
                 "range", "valid_fraction", "bound", "network", "protocol_agreement", "stale_valid", "disconnections",
                 "episodes",
                 "detection_delay_s", "repair_time_s", "repairs", "unit_outages", "messages", "daemons",
                 "daemons_ok", "required_valid", "meets_required", "success")

    @property
    def repair(self) -> bool:
        return self.policy != "none"

    @property
    def meets_required(self) -> bool:
        """The valid fraction reached `required_valid` (True when none was required)."""
        return self.required_valid is None or self.valid_fraction >= self.required_valid

    @property
    def success(self) -> bool:
        """The daemons stayed up, the network was kept or restored, and the required share was met."""
        return self.daemons_ok and self.network != "not kept" and self.meets_required

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.JSON_KEYS}

    def reports(self) -> list[tuple[float, int, bool]]:
        """(t, rover, valid) of every validity report received."""
        return [(t, who, bool(r.valid)) for t, who, r in (self.records.reports if self.records else [])]


def _fmt(q: dict) -> str:
    if q["median"] is None:
        return "none"
    return f"median {q['median']:.1f} s, p95 {q['p95']:.1f} s"


def _at(t: float | None) -> str:
    return "-" if t is None else f"{t:.1f}"


def episode_line(e: dict) -> str:
    """One disconnection in words: cause, detection, decision, drive, restoration."""
    cause = [f"unit{'s' if len(e['lost_units']) > 1 else ''} {', '.join(map(str, e['lost_units']))} out of sight"
             ] if e["lost_units"] else []
    if e["lost_vehicles"]:
        cause.append(f"rover{'s' if len(e['lost_vehicles']) > 1 else ''} "
                     f"{', '.join(map(str, e['lost_vehicles']))} cut off")
    end = "still disconnected at the end" if e["end"] is None else f"valid again at {e['end']:.1f} s"
    drive = ("no drive" if e["drive_start"] is None else
             f"drive {e['drive_start']:.1f}-{e['drive_end']:.1f} s, first valid after it "
             f"{_at(e['valid_after_drive'])}")
    detected = "never" if e["detected"] is None else f"at {e['detected']:.1f} s"
    return (f"    {e['start']:6.1f} s: {' and '.join(cause) or 'invalid'}; detected {detected}; {e['decision']}; "
            f"{drive}; {end}")


def table(r: MissionReport) -> str:
    rep = r.repairs
    pct = lambda x: "-" if x is None else f"{100 * x:.1f} %"  # noqa: E731
    lines = [f"mission on '{r.world}' (seed {r.seed}): {r.vehicles} rovers, {r.units} units, {r.duration_s:g} s "
             f"simulated, transport {r.transport}, sensing {r.sensing}, policy {r.policy}, "
             f"range {'unlimited' if r.range is None else f'{r.range:g} m'}",
             f"  network valid (truth)      {pct(r.valid_fraction)} of the time; the best possible (Algorithm 6 "
             f"placing every instant, an estimate) {pct(r.bound)}",
             "  fleet agrees with truth    " + ("no report received" if r.protocol_agreement is None
                                               else f"{pct(r.protocol_agreement)} of the time"),
             f"  late valid verdicts        {r.stale_valid['instants']} of {r.stale_valid['judged']} rover-instants "
             "said valid after the truth had been invalid for over 2 s",
             f"  disconnections             {r.disconnections}" +
             (f", {sum(1 for e in r.episodes if e['end'] is None)} still open at the end" if r.disconnections else "")]
    lines += [episode_line(e) for e in r.episodes]
    lines += [f"  detection delay            {_fmt(r.detection_delay_s)}",
              f"  restore time               {_fmt(r.repair_time_s)}",
              f"  repairs                    {rep['succeeded']} of {rep['drives']} drives restored their unit's "
              f"sight at no other cost ({rep['tried']} events tried, {rep['to_ground_station']} to the ground "
              f"station, {rep['placements']} placements by it, their drives among the drives)",
              "  drive outcomes             " + (", ".join(f"{k} {v}" for k, v in rep["drive_outcomes"].items())
                                               or "no drive"),
              f"  unit outages               {r.unit_outages['ended']} of {r.unit_outages['count']} ended "
              "before the mission did" + (f" ({r.unit_outages['young']} of the others began in its last 15 s)"
                                          if r.unit_outages.get("young") else "")]
    for name, m in r.messages.items():
        lines.append(f"  messages over {name:<12} {m['count']} ({m['bytes'] / 1024:.1f} KiB)")
    lines.append("  daemons (CPU s, peak MiB): " + ", ".join(
        f"{d['name']} {d['cpu_s']:.1f}/{d['max_rss_mb']:.0f}" for d in r.daemons))
    for p in r.problems:
        lines.append(f"  problem: {p}")
    lines.append(f"  wall time {r.wall_s:.1f} s")
    required = ("" if r.required_valid is None else
                f", {'at least' if r.meets_required else 'BELOW'} the required {100 * r.required_valid:.1f} %")
    lines.append(f"daemons {'all up' if r.daemons_ok else 'FAILED'}; network {r.network.upper()} "
                 f"(valid {pct(r.valid_fraction)}{required})" + (": MISSION SUCCEEDED" if r.success else ""))
    return "\n".join(lines)
