"""sightlink-unit end to end: real gpsd (gpsfake) → the daemon process → Zenoh → a real subscriber.

The subscriber checks every beacon's signature with the fleet key and every position against
the trajectory the NMEA file was written from.
"""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from comms.auth import Verifier, fleet_key
from comms.codec import Frame
from comms.messages import UnitBeacon
from comms.transport import FleetKeys
from comms.zenoh_transport import ZenohSettings, ZenohTransport
from gpsfeed import gpsfake, needs_gpsfake
from helpers import free_port
from planning.loaders import load_world
from sim import nmea
from test_nmea import _dops

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "sightlink-unit.service"
KEY = bytes(range(100, 132))
UNIT_ID = 42


def config(tmp_path, zenoh_port: int, gpsd_port: int, rate: float = 5.0) -> Path:
    path = tmp_path / "unit.toml"
    path.write_text(f"""unit_id = {UNIT_ID}
fleet = "gpstest"
world = "field"
beacon_rate_hz = {rate}
[security]
key_hex = "{KEY.hex()}"
[gpsd]
port = {gpsd_port}
fix_timeout_s = 2.0
[zenoh]
connect = ["tcp/127.0.0.1:{zenoh_port}"]
""")
    return path


def start_daemon(cfg: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "unit.daemon", "--config", str(cfg)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def stop_daemon(proc: subprocess.Popen) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        code = proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        code = proc.wait()
    return code, proc.stderr.read()


async def collect(port: int, until, timeout: float, start=None) -> tuple[list[UnitBeacon], Verifier]:
    """Signed beacons on the fleet's beacon keys until `until(beacons)` or `timeout` seconds;
    `start()` runs once the subscriber listens (so that no early beacon is lost)."""
    verifier = Verifier(fleet_key(KEY))
    beacons: list[UnitBeacon] = []
    keys = FleetKeys("gpstest")

    def on_sample(key: str, data: bytes) -> None:
        frame = verifier.decode(data)
        if isinstance(frame, Frame) and key == keys.beacon(UNIT_ID) and frame.sender == UNIT_ID:
            beacons.append(frame.message)

    async with ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",))) as transport:
        transport.subscribe(keys.beacon("*"), on_sample)
        if start is not None:
            start()
        end = time.monotonic() + timeout
        while time.monotonic() < end and not until(beacons):
            await asyncio.sleep(0.1)
    return beacons, verifier


@needs_gpsfake
@pytest.mark.slow
def test_beacons_follow_the_trajectory_and_report_no_fix(tmp_path):
    origin = load_world("field").origin
    # gpsd needs a few seconds to recognise gpsfake's device (its first epochs are lost), so
    # the unit stands at the start for 12 s; then it walks, and loses its fix for 4 s
    samples = nmea.walk([(10, 10), (60, 10), (60, 45)], speed=5.0, rate_hz=1.0, no_fix=[(20.0, 24.0)], wait_s=12)
    track = nmea.write_track(tmp_path / "walk.nmea", origin, samples)
    zport = free_port()
    procs = []
    with gpsfake(track, cycle=0.06) as gport:  # 6 sentences per epoch: ≈ 0.4 s per epoch
        try:
            beacons, verifier = asyncio.run(collect(
                zport, until=lambda b: len(b) > 10 and math.hypot(b[-1].x - 60, b[-1].y - 45) < 0.01,
                timeout=60, start=lambda: procs.append(start_daemon(config(tmp_path, zport, gport)))))
        finally:
            code, err = stop_daemon(procs[0])
    assert code == 0, err[-2000:]
    assert "impossible position" not in err  # gpsd's mode before its first position is no fix
    assert verifier.rejected == 0 and beacons, dict(verifier.counts)
    fixed = [b for b in beacons if b.fix]
    truth = np.array([[s.x, s.y] for s in samples if s.fix])
    xy = np.array([[b.x, b.y] for b in fixed])
    # every reported position is a position of the trajectory (float32 on the wire: < 1 cm here)
    error = np.min(np.hypot(*(xy[:, None, :] - truth[None, :, :]).transpose(2, 0, 1)), axis=1)
    assert error.max() < 0.01, error.max()
    # and the unit is followed along the whole walk, in order
    nearest = np.argmin(np.hypot(*(xy[:, None, :] - truth[None, :, :]).transpose(2, 0, 1)), axis=1)
    assert np.all(np.diff(nearest) >= 0) and nearest[-1] == len(truth) - 1
    walked = [i for i in range(len(samples)) if samples[i].t >= 12 and samples[i].fix]
    assert len(set(nearest)) >= 0.8 * len(walked)
    # the no-fix stretch arrives as beacons without a position, between fixes
    first_fix = next(i for i, b in enumerate(beacons) if b.fix)
    gap = [b for b in beacons[first_fix:] if not b.fix]
    assert gap and all((b.x, b.y) == (0.0, 0.0) and b.accuracy_m is None for b in gap)
    assert all(b.fix_mode == 1 for b in gap[1:-1])
    # accuracy: gpsd's estimate from the sky the NMEA carried (15 m UERE × the larger DOP)
    accuracy = [b.accuracy_m for b in fixed if b.accuracy_m is not None]
    assert accuracy and accuracy[-1] == pytest.approx(15 * max(_dops(nmea.SKY)), rel=0.02)
    # gpsd says 2-D until a cycle's GGA has brought the altitude
    assert {b.fix_mode for b in fixed} <= {2, 3} and fixed[-1].fix_mode == 3


@needs_gpsfake
@pytest.mark.slow
def test_without_gpsd_the_unit_beacons_no_fix_and_picks_gpsd_up_later(tmp_path):
    origin = load_world("field").origin
    samples = nmea.walk([(20, 20), (25, 20)], speed=1.0, rate_hz=1.0, wait_s=40)
    track = nmea.write_track(tmp_path / "still.nmea", origin, samples)
    zport, gport = free_port(), free_port()
    proc = start_daemon(config(tmp_path, zport, gport, rate=4.0))
    try:
        async def scenario():
            early, _ = await collect(zport, until=lambda b: len(b) >= 4, timeout=30)
            with gpsfake(track, port=gport, cycle=0.05):
                late, _ = await collect(zport, until=lambda b: any(x.fix for x in b), timeout=30)
            return early, late
        early, late = asyncio.run(scenario())
    finally:
        code, err = stop_daemon(proc)
    assert code == 0, err[-2000:]
    assert len(early) >= 4 and all(b.fix == 0 and b.fix_mode == 0 for b in early)
    fix = next(b for b in late if b.fix)
    assert min(math.hypot(fix.x - s.x, fix.y - s.y) for s in samples) < 0.01
    assert "gpsd at 127.0.0.1" in err  # the refused connection was logged, not fatal


@needs_gpsfake
@pytest.mark.slow
def test_beacons_over_xbee_and_zenoh_at_once(tmp_path):
    """The radio path: the daemon's [xbee] module and a rover's module on the XBee emulator."""
    from comms.xbee_transport import XBeeConfig, XBeeTransport
    from sim.radio import RadioConfig, RadioThread

    origin = load_world("field").origin
    # the unit stands while the daemon and the listener's radio start, then walks
    samples = nmea.walk([(30, 30), (30, 50)], speed=4.0, rate_hz=1.0, wait_s=15)
    track = nmea.write_track(tmp_path / "walk.nmea", origin, samples)
    zport = free_port()
    keys = FleetKeys("gpstest")
    with RadioThread(RadioConfig(modules=2)) as radio, gpsfake(track, cycle=0.1) as gport:
        cfg = config(tmp_path, zport, gport, rate=4.0)
        cfg.write_text(cfg.read_text() + f'[xbee]\nport = "{radio.ports[0]}"\n')
        proc = start_daemon(cfg)
        try:
            async def listen():
                verifier = Verifier(fleet_key(KEY))
                heard: list[tuple[str, UnitBeacon]] = []
                xbee = XBeeTransport(XBeeConfig(port=radio.ports[1]), keys)
                zenoh = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{zport}",)))
                async with xbee, zenoh:
                    for name, t in (("xbee", xbee), ("zenoh", zenoh)):
                        t.subscribe(keys.beacon("*"), lambda k, d, name=name: heard.append(
                            (name, Verifier(fleet_key(KEY)).decode(d))))
                    end = time.monotonic() + 60
                    while time.monotonic() < end:
                        fixes = [b for n, b in heard if n == "xbee" and isinstance(b, Frame) and b.message.fix]
                        if fixes and math.hypot(fixes[-1].message.x - 30, fixes[-1].message.y - 50) < 0.01:
                            break
                        await asyncio.sleep(0.1)
                return heard, verifier
            heard, _ = asyncio.run(listen())
        finally:
            code, err = stop_daemon(proc)
    assert code == 0, err[-2000:]
    by_path = {name: [f.message for n, f in heard if n == name and isinstance(f, Frame)] for name in ("xbee", "zenoh")}
    assert by_path["xbee"] and by_path["zenoh"], {k: len(v) for k, v in by_path.items()}
    assert all(isinstance(f, Frame) for _, f in heard)  # every copy authenticates
    truth = np.array([[s.x, s.y] for s in samples])
    for beacons in by_path.values():
        xy = np.array([[b.x, b.y] for b in beacons if b.fix])
        assert len(xy), {k: [(b.fix, round(b.x, 2), round(b.y, 2)) for b in v][-5:] for k, v in by_path.items()}
        assert np.min(np.hypot(*(xy[:, None, :] - truth[None, :, :]).transpose(2, 0, 1)), axis=1).max() < 0.01


def test_the_daemon_tells_systemd_it_is_ready_and_alive(tmp_path):
    """READY=1, STATUS= and WATCHDOG=1 datagrams on a real NOTIFY_SOCKET, then SIGTERM → exit 0."""
    import socket as socketlib

    path = str(tmp_path / "notify")
    with socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_DGRAM) as sock:
        sock.bind(path)
        sock.settimeout(1.0)
        env = dict(os.environ, PYTHONPATH=str(REPO), NOTIFY_SOCKET=path, WATCHDOG_USEC="1000000")
        cfg = config(tmp_path, free_port(), free_port(), rate=4.0)  # no gpsd there: beacons without a fix
        proc = subprocess.Popen([sys.executable, "-m", "unit.daemon", "--config", str(cfg)], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        got: list[str] = []
        try:
            end = time.monotonic() + 30
            while time.monotonic() < end and not ("READY=1" in got and got.count("WATCHDOG=1") >= 3):
                try:
                    got += sock.recv(4096).decode().split("\n")
                except TimeoutError:
                    pass
        finally:
            code, err = stop_daemon(proc)
    assert "READY=1" in got and got.count("WATCHDOG=1") >= 3, (got, err[-1000:])
    assert any(line.startswith("STATUS=unit 42") for line in got)
    assert code == 0, err[-1000:]


@needs_gpsfake
@pytest.mark.slow
@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_the_daemon_runs_under_its_units_system_call_filter(tmp_path):
    """systemd/sightlink-unit.service's own SystemCallFilter= (libseccomp, no systemd): the
    daemon reads gpsd, tells systemd it is ready, publishes a fixed, signed beacon over Zenoh,
    and exits 0 on SIGTERM."""
    pytest.importorskip("pyseccomp")
    import socket as socketlib

    from unitfiles import popen_under_filter

    origin = load_world("field").origin
    samples = nmea.walk([(20, 30), (25, 30)], speed=1.0, rate_hz=1.0, wait_s=30)
    track = nmea.write_track(tmp_path / "still.nmea", origin, samples)
    zport, path = free_port(), str(tmp_path / "notify")
    procs: list[subprocess.Popen] = []
    said: list[str] = []

    def start() -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO), NOTIFY_SOCKET=path, WATCHDOG_USEC="2000000")
        procs.append(popen_under_filter(UNIT, [sys.executable, "-m", "unit.daemon", "--config", str(cfg)],
                                        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))

    with socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_DGRAM) as sock, gpsfake(track, cycle=0.05) as gport:
        sock.bind(path)
        sock.setblocking(False)
        cfg = config(tmp_path, zport, gport, rate=4.0)
        try:
            beacons, verifier = asyncio.run(collect(zport, until=lambda b: any(x.fix for x in b),
                                                    timeout=60, start=start))
            while True:
                try:
                    said += sock.recv(4096).decode().split("\n")
                except BlockingIOError:
                    break
        finally:
            code, err = stop_daemon(procs[0])
    assert code == 0, err[-2000:]  # not 159 (SIGSYS) nor a traceback from a refused call
    assert "READY=1" in said and "WATCHDOG=1" in said, said
    assert verifier.rejected == 0
    fix = next(b for b in beacons if b.fix)
    assert min(math.hypot(fix.x - s.x, fix.y - s.y) for s in samples) < 0.01
