"""sim.nmea: checksums, coordinate fields, and real gpsd (via gpsfake) reading the trajectory back."""

from __future__ import annotations

import datetime as dt
import functools
import math
import operator

import numpy as np
import pytest
from hypothesis import given, strategies as st

from gpsfeed import gpsfake, needs_gpsfake, watch
from planning.loaders import load_world
from planning.world import Origin
from sim import nmea


def _xor(body: str) -> int:
    return functools.reduce(operator.xor, body.encode(), 0)


def test_checksum_of_a_published_example():
    # the GGA example of the NMEA 0183 literature, checksum 47
    body = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    assert nmea.checksum(body) == "47"
    assert nmea.sentence(body) == f"${body}*47\r\n"


def _fields(line: str) -> list[str]:
    assert line.startswith("$") and line.endswith("\r\n")
    body, cs = line[1:-2].split("*")
    assert int(cs, 16) == _xor(body)
    return body.split(",")


def _angle(value: str, hemi: str, degree_digits: int) -> float:
    deg = int(value[:degree_digits]) + float(value[degree_digits:]) / 60.0
    return -deg if hemi in "SW" else deg


@given(st.floats(-89.9, 89.9), st.floats(-179.9, 179.9), st.integers(0, 86399), st.floats(0, 30))
def test_epoch_fields_encode_the_position(lat, lon, second, speed):
    when = dt.datetime(2026, 3, 1, tzinfo=dt.timezone.utc) + dt.timedelta(seconds=second)
    rmc, gga, gsa, *gsv = nmea.epoch(when, lat, lon, 12.5, speed_ms=speed, course_deg=123.4)
    r, g, a = _fields(rmc), _fields(gga), _fields(gsa)
    assert r[0] == "GPRMC" and r[2] == "A" and g[0] == "GPGGA" and a[0] == "GPGSA"
    for f in (r[3:7], g[2:6]):
        assert abs(_angle(f[0], f[1], 2) - lat) < 2e-8 and abs(_angle(f[2], f[3], 3) - lon) < 2e-8
        assert len(f[0].split(".")[0]) == 4 and len(f[2].split(".")[0]) == 5
    assert r[1] == g[1] == when.strftime("%H%M%S.00") and r[9] == when.strftime("%d%m%y")
    assert abs(float(r[7]) * 1852 / 3600 - speed) < 1e-3 and r[8] == "123.40"
    assert g[6] == "1" and a[2] == "3" and float(g[9]) == 12.5
    seen = [int(f[i]) for f in map(_fields, gsv) for i in range(4, len(f), 4)]
    assert seen == [p for p, _, _ in nmea.SKY]


def test_no_fix_epoch_has_no_position():
    rmc, gga, gsa, *_ = nmea.epoch(dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc), None, None)
    r, g, a = _fields(rmc), _fields(gga), _fields(gsa)
    assert r[2] == "V" and r[3] == r[5] == "" and g[6] == "0" and g[2] == g[4] == "" and a[2] == "1"


def test_walk_samples_the_path_at_the_rate():
    samples = nmea.walk([(0, 0), (10, 0), (10, 10)], speed=2.0, rate_hz=2.0, no_fix=[(3.0, 4.0)], wait_s=1)
    assert len(samples) == 23 and samples[-1].t == pytest.approx(11.0)
    assert (samples[1].x, samples[1].y) == (0.0, 0.0)
    assert (samples[6].x, samples[6].y) == pytest.approx((4.0, 0.0))
    assert (samples[17].x, samples[17].y) == pytest.approx((10.0, 5.0))
    assert [s.t for s in samples if not s.fix] == [3.0, 3.5]


def _dops(sky) -> tuple[float, float]:
    """xdop, ydop of a constellation, from the geometry matrix (independent of gpsd)."""
    el, az = np.radians([e for _, e, _ in sky]), np.radians([a for _, _, a in sky])
    g = np.column_stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el), np.ones(len(sky))])
    q = np.linalg.inv(g.T @ g)
    return math.sqrt(q[0, 0]), math.sqrt(q[1, 1])


@needs_gpsfake
@pytest.mark.slow
def test_gpsd_reads_the_trajectory_back(tmp_path):
    origin = load_world("field").origin
    # gpsd spends its first second or so recognising the device, so the walk starts after
    # a wait at the start point, and the no-fix stretch is in the middle
    # (at 0.18 s an epoch, 40 epochs cover the seconds gpsd needs to recognise the device)
    samples = nmea.walk([(5, 5), (40, 5), (40, 30)], speed=5.0, rate_hz=1.0, no_fix=[(42.0, 44.0)], wait_s=40)
    path = nmea.write_track(tmp_path / "walk.nmea", origin, samples)
    with gpsfake(path, cycle=0.03) as port:
        reports = watch(port, seconds=len(samples) * 6 * 0.03 + 3)
    tpv = [r for r in reports if r["class"] == "TPV"]
    # gpsd may say mode 2 before a cycle has brought the position: such a report has no lat
    fixes = [r for r in tpv if r.get("mode", 0) >= 2 and "lat" in r]
    assert any(r.get("mode") == 1 for r in tpv), "the no-fix epochs reach gpsd as no fix"
    truth = np.array([[s.x, s.y] for s in samples if s.fix])
    xy = origin.from_geo(np.array([[r["lat"], r["lon"]] for r in fixes]))
    error = np.min(np.hypot(*(xy[:, None, :] - truth[None, :, :]).transpose(2, 0, 1)), axis=1)
    walked = truth[40:]
    reached = np.min(np.hypot(*(walked[:, None, :] - xy[None, :, :]).transpose(2, 0, 1)), axis=1)
    assert error.max() < 0.01 and reached.max() < 0.01, "every epoch of the walk reaches gpsd"
    # gpsd's horizontal error estimates come from the sky we sent: 15 m of UERE times the DOPs
    xdop, ydop = _dops(nmea.SKY)
    with_error = [r for r in fixes if "epx" in r]
    assert with_error
    assert with_error[-1]["epx"] == pytest.approx(15 * xdop, rel=0.02)
    assert with_error[-1]["epy"] == pytest.approx(15 * ydop, rel=0.02)
