"""The mission in Foxglove while it runs, and its daemons' logs for the recording.

Two hooks of `sim.mission.run_mission` (called every quarter second with the run):

- :class:`DaemonLogs` reads the new lines of every process's log (``NAME.log`` in the run's
  directory, lines ``LEVEL logger: message`` as the daemons write them) and keeps them with
  the monotonic instant they were read; :meth:`DaemonLogs.records` turns those instants into
  the mission's simulated time (before the mission's clock started: 0) for the recording's
  ``/foxglove/log``.
- :class:`LiveView` serves `groundstation.fleetview`'s live view (``--foxglove PORT``):
  the vehicles' and units' newest reports as the monitor received them, the line-of-sight
  links among them, each repair's path, and the daemons' log lines, all on the wall clock.

O(new log bytes + new records) per call.
"""

from __future__ import annotations

import time
from pathlib import Path

_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


class DaemonLogs:
    """Tails every process's log file; see the module docstring."""

    def __init__(self) -> None:
        self.offsets: dict[Path, int] = {}
        self.partial: dict[Path, str] = {}
        self.lines: list[tuple[float, str, str, str]] = []  # (monotonic, level, name, message)
        self.t0: float | None = None
        self.speedup = 1.0
        self.read = 0  # lines handed to a live view so far

    def __call__(self, run) -> None:
        self.t0, self.speedup = run.t0, run.spec.speedup
        now = time.monotonic()
        for path in sorted(Path(run.processes.directory).glob("*.log")):
            try:
                with open(path, "rb") as f:
                    f.seek(self.offsets.get(path, 0))
                    data = f.read(1 << 20)
                    self.offsets[path] = f.tell()
            except OSError:
                continue
            text = self.partial.pop(path, "") + data.decode("utf-8", "replace")
            *complete, rest = text.split("\n")
            if rest:
                self.partial[path] = rest
            for line in complete:
                if line.strip():
                    self.lines.append((now, *parse_line(path.stem, line)))

    def records(self) -> list[tuple[float, str, str, str]]:
        """(simulated s, level, name, message) per line, in the order read."""
        t0 = self.t0 if self.t0 is not None else (self.lines[0][0] if self.lines else 0.0)
        return [(max(0.0, (mono - t0) * self.speedup), level, name, msg) for mono, level, name, msg in self.lines]


def parse_line(process: str, line: str) -> tuple[str, str, str]:
    """(level, name, message) of a daemon's log line; other lines are INFO from the process."""
    head, _, rest = line.partition(" ")
    if head in _LEVELS and ": " in rest:
        logger, _, message = rest.partition(": ")
        return head, f"{process} {logger}", message
    return "INFO", process, line


class LiveView:
    """The live Foxglove view of a running mission (``sightlink-sim mission --foxglove PORT``)."""

    def __init__(self, world, port: int, host: str = "127.0.0.1", range_m: float | None = None,
                 logs: DaemonLogs | None = None) -> None:
        from groundstation.fleetview import LiveFleet, start_live

        self.server, view = start_live(world, port, host, name="sightlink mission")
        self.fleet = LiveFleet(view, range_m)
        self.logs = logs
        self.seen = {"states": 0, "beacons": 0, "repairs": 0}

    def __call__(self, run) -> None:
        from groundstation.fleetview import now_ns

        rec = run.monitor.records
        for _, s in rec.states[self.seen["states"]:]:
            self.fleet.state(s)
        for _, b in rec.beacons[self.seen["beacons"]:]:
            self.fleet.beacon(b)
        for _, who, d in rec.repairs[self.seen["repairs"]:]:
            path = d.get("path") if isinstance(d, dict) else None
            if isinstance(path, list) and path:
                self.fleet.orders([{"vehicle": who, "goal": path[-1], "waypoints": path}])
        self.seen = {"states": len(rec.states), "beacons": len(rec.beacons), "repairs": len(rec.repairs)}
        if self.logs is not None:
            t = now_ns()
            for _, level, name, message in self.logs.lines[self.logs.read:]:
                self.fleet.view.log(t, level, name, message)
            self.logs.read = len(self.logs.lines)

    def close(self) -> None:
        self.server.stop()
