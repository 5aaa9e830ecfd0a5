"""NMEA 0183 output of a GNSS receiver that rides on a unit: a log file for gpsd's `gpsfake`.

Problem: the unit beacon daemon reads its position from gpsd, and tests need gpsd to report a
known trajectory. This module turns a unit trajectory in the world's local frame (x east,
y north, metres; `planning.world.Origin` maps it to WGS84) into one NMEA epoch per sample:
RMC (time, date, position, speed, course), GGA (fix quality, satellites, HDOP, altitude),
GSA (fix mode 1/2/3, satellites used, PDOP/HDOP/VDOP) and GSV (the satellites in view,
azimuth and elevation), each with its XOR checksum. gpsd needs GSV to work out its own
dilutions of precision and from them the error estimates `epx`/`epy` (≈ 15 m × xdop/ydop);
without it a client sees no horizontal accuracy. A sample without a fix gives the
receiver's no-fix sentences (RMC status V, GGA quality 0, GSA mode 1, empty position
fields), as a real receiver sends them.

Feed the file to gpsd with `gpsfake -P PORT -1 -c 0.25 FILE` (its own gpsd on 127.0.0.1).
Complexity: O(samples). Positions are written to 10⁻⁶ arc-minutes (≈ 2 mm).
"""

from __future__ import annotations

import datetime as dt
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planning.world import Origin

_KNOT = 1852.0 / 3600.0  # m/s

#: the receiver's sky: (PRN, elevation °, azimuth °) of the satellites it uses
SKY: tuple[tuple[int, int, int], ...] = (
    (1, 70, 30), (2, 45, 100), (3, 30, 170), (4, 60, 220), (5, 20, 280), (6, 35, 330),
    (7, 15, 60), (8, 50, 150), (9, 25, 250),
)


@dataclass(frozen=True)
class Sample:
    """Where the receiver is at `t` seconds after the start; `fix` False means no fix at all."""

    t: float
    x: float
    y: float
    fix: bool = True
    hdop: float = 0.9


def checksum(body: str) -> str:
    """The two hex digits of the XOR of every character between '$' and '*'."""
    value = 0
    for ch in body.encode("ascii"):
        value ^= ch
    return f"{value:02X}"


def sentence(body: str) -> str:
    """`$body*CS` with CR LF, `body` without the '$'."""
    return f"${body}*{checksum(body)}\r\n"


def _lat(lat: float) -> tuple[str, str]:
    deg = int(abs(lat))
    minutes = (abs(lat) - deg) * 60.0
    if round(minutes, 6) >= 60.0:  # 59.9999999' would print as 60.000000'
        deg, minutes = deg + 1, 0.0
    return f"{deg:02d}{minutes:09.6f}", "N" if lat >= 0 else "S"


def _lon(lon: float) -> tuple[str, str]:
    deg = int(abs(lon))
    minutes = (abs(lon) - deg) * 60.0
    if round(minutes, 6) >= 60.0:
        deg, minutes = deg + 1, 0.0
    return f"{deg:03d}{minutes:09.6f}", "E" if lon >= 0 else "W"


def epoch(when: dt.datetime, lat: float | None, lon: float | None, alt: float = 0.0, *,
          speed_ms: float = 0.0, course_deg: float = 0.0, hdop: float = 0.9,
          sky: Sequence[tuple[int, int, int]] = SKY, talker: str = "GP") -> list[str]:
    """RMC, GGA, GSA and GSV sentences of one receiver epoch; `lat` None means no fix.

    `course_deg` is a compass course (0 = north, clockwise), as NMEA has it; `sky` lists
    (PRN, elevation, azimuth) of the satellites in view (at most 12 are used).
    """
    hms = when.strftime("%H%M%S.") + f"{when.microsecond // 10000:02d}"
    date = when.strftime("%d%m%y")
    prns = [p for p, _, _ in sky][:12]
    if lat is None or lon is None:
        rmc = f"{talker}RMC,{hms},V,,,,,,,{date},,,N"
        gga = f"{talker}GGA,{hms},,,,,0,00,99.99,,M,,M,,"
        gsa = f"{talker}GSA,A,1" + "," * 12 + ",99.99,99.99,99.99"
        return [sentence(rmc), sentence(gga), sentence(gsa), *gsv(sky, talker, snr=None)]
    la, ns = _lat(lat)
    lo, ew = _lon(lon)
    vdop = 1.3 * hdop
    pdop = math.hypot(hdop, vdop)
    rmc = (f"{talker}RMC,{hms},A,{la},{ns},{lo},{ew},{speed_ms / _KNOT:.3f},{course_deg % 360.0:.2f},"
           f"{date},,,A")
    gga = f"{talker}GGA,{hms},{la},{ns},{lo},{ew},1,{len(prns):02d},{hdop:.2f},{alt:.2f},M,0.0,M,,"
    used = ",".join(f"{p:02d}" for p in prns) + "," * (12 - len(prns))
    gsa = f"{talker}GSA,A,3,{used},{pdop:.2f},{hdop:.2f},{vdop:.2f}"
    return [sentence(rmc), sentence(gga), sentence(gsa), *gsv(sky, talker)]


def gsv(sky: Sequence[tuple[int, int, int]], talker: str = "GP", snr: int | None = 40) -> list[str]:
    """GSV sentences (four satellites each) for `sky`; `snr` None leaves the signal empty."""
    groups = [sky[i:i + 4] for i in range(0, len(sky), 4)] or [()]
    level = "" if snr is None else f"{snr:02d}"
    return [sentence(f"{talker}GSV,{len(groups)},{k + 1},{len(sky):02d}"
                     + "".join(f",{p:02d},{e:02d},{a:03d},{level}" for p, e, a in group))
            for k, group in enumerate(groups)]


def track(origin: Origin, samples: Sequence[Sample], start: dt.datetime | None = None) -> str:
    """The NMEA text of a trajectory: one epoch per sample, speed and course from the next sample."""
    if start is None:
        start = dt.datetime.now(dt.timezone.utc)
    if not samples:
        return ""
    xy = np.array([[s.x, s.y] for s in samples], dtype=float)
    geo = origin.to_geo(xy)
    out: list[str] = []
    for i, s in enumerate(samples):
        j = min(i + 1, len(samples) - 1)
        k = j - 1 if j == i else i
        dt_s = samples[j].t - samples[k].t
        dx, dy = xy[j] - xy[k]
        speed = math.hypot(dx, dy) / dt_s if dt_s > 0 else 0.0
        course = math.degrees(math.atan2(dx, dy)) % 360.0  # compass: from north, clockwise
        when = start + dt.timedelta(seconds=s.t)
        lat, lon = (geo[i] if s.fix else (None, None))
        out += epoch(when, lat, lon, origin.alt, speed_ms=speed, course_deg=course, hdop=s.hdop)
    return "".join(out)


def write_track(path: str | os.PathLike, origin: Origin, samples: Sequence[Sample],
                start: dt.datetime | None = None) -> Path:
    """Write `track(...)` to `path` (for gpsfake) and return the path."""
    p = Path(path)
    p.write_text(track(origin, samples, start), newline="")
    return p


def walk(waypoints: Iterable[Sequence[float]], speed: float, rate_hz: float = 1.0,
         no_fix: Sequence[tuple[float, float]] = (), wait_s: float = 0.0) -> list[Sample]:
    """Samples of a unit walking `waypoints` at `speed` m/s, `rate_hz` epochs a second.

    The unit first stands `wait_s` seconds at the first waypoint (gpsd needs a second or so
    to recognise a new device, so a replay loses its first epochs). `no_fix` lists
    (start, end) time intervals in seconds in which the receiver has no fix.
    """
    pts = np.asarray(list(waypoints), dtype=float).reshape(-1, 2)
    if speed <= 0 or rate_hz <= 0:
        raise ValueError("speed and rate must be positive")
    seg = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    duration = wait_s + arc[-1] / speed
    times = np.arange(0.0, duration + 1e-9, 1.0 / rate_hz)
    s = np.maximum(times - wait_s, 0.0) * speed
    x = np.interp(s, arc, pts[:, 0])
    y = np.interp(s, arc, pts[:, 1])
    return [Sample(float(t), float(px), float(py), fix=not any(a <= t < b for a, b in no_fix))
            for t, px, py in zip(times, x, y)]
