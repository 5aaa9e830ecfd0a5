"""unit: the beacon's pure state, the beacon on the wire, the configuration, the systemd unit, CLI errors."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, strategies as st

from comms import codec
from comms.auth import Signer, Verifier
from comms.codec import SIG_SIZE, Frame
from comms.messages import UnitBeacon
from planning.errors import SightlinkError
from planning.loaders import load_world
from planning.world import Origin
from unit.config import _SCHEMA, load_config, parse_config
from unit.daemon import BeaconState, GpsReading, reading_from

import unitfiles

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "systemd" / "unit.example.toml"
UNIT = REPO / "systemd" / "sightlink-unit.service"
ORIGIN = Origin(45.42, -75.69, 70.0)


# ------------------------------------------------------------------ pure state

def test_no_reading_is_no_fix():
    b = BeaconState(7, ORIGIN).beacon(100.0)
    assert (b.unit_id, b.fix, b.x, b.y, b.accuracy_m) == (7, 0, 0.0, 0.0, None)


@given(st.floats(-20, 20), st.floats(-20, 20))
def test_fix_is_the_local_position_of_the_reading(dx, dy):
    lat, lon = ORIGIN.to_geo([[dx * 100, dy * 100]])[0]
    state = BeaconState(7, ORIGIN)
    state.observe(GpsReading(3, lat, lon, 4.2, received=10.0))
    b = state.beacon(10.5)
    assert b.fix == 1 and b.fix_mode == 3 and b.accuracy_m == 4.2
    assert math.hypot(b.x - dx * 100, b.y - dy * 100) < 1e-6


@pytest.mark.parametrize("mode", [0, 1])
def test_a_reading_without_fix_is_reported_as_no_fix(mode):
    state = BeaconState(7, ORIGIN)
    lat, lon = ORIGIN.to_geo([[30.0, 40.0]])[0]
    state.observe(GpsReading(3, lat, lon, None, 1.0))
    state.observe(GpsReading(mode, lat, lon, None, 2.0))  # the last position is not kept alive
    b = state.beacon(2.1)
    assert (b.fix, b.x, b.y, b.fix_mode) == (0, 0.0, 0.0, mode)


def test_stale_fix_lost_gpsd_and_poor_accuracy_are_no_fix():
    lat, lon = ORIGIN.to_geo([[3.0, 4.0]])[0]
    state = BeaconState(7, ORIGIN, fix_timeout_s=2.0, max_accuracy_m=5.0)
    state.observe(GpsReading(2, lat, lon, 4.9, 10.0))
    assert state.beacon(12.0).fix == 1 and state.beacon(12.0).fix_mode == 2
    assert state.beacon(12.1).fix == 0 and state.beacon(12.1).fix_mode == 0
    state.observe(GpsReading(3, lat, lon, 5.1, 13.0))
    assert state.beacon(13.0).fix == 0
    state.observe(GpsReading(3, lat, lon, None, 14.0))  # no estimate: accepted
    assert state.beacon(14.0).fix == 1
    state.gps_lost()
    assert state.beacon(14.0).fix == 0 and state.status(14.0) == "gpsd unreachable"


@pytest.mark.parametrize("lat, lon", [(math.nan, 0.0), (91.0, 0.0), (0.0, math.inf), (0.0, 200.0)])
def test_impossible_positions_are_counted_and_ignored(lat, lon):
    state = BeaconState(7, ORIGIN)
    state.observe(GpsReading(3, lat, lon, None, 1.0))
    assert state.rejected == 1 and state.beacon(1.0).fix == 0


def test_reading_from_gpsd_py3_response(caplog):
    import gpsd
    r = gpsd.GpsResponse()
    r.mode, r.lat, r.lon, r.error = 3, 45.0, -75.0, {"x": 8.5, "y": 10.5, "v": 26.9}
    assert reading_from(r, 5.0) == GpsReading(3, 45.0, -75.0, 10.5, 5.0)
    r.error = {"x": 0, "y": 0}
    assert reading_from(r, 5.0).accuracy_m is None
    # gpsd-py3 turns a missing position into (0, 0), as at every start: no position yet, so
    # nothing new (a beacon without a fix), neither an impossible position nor a warning
    r.lat = r.lon = 0.0
    state = BeaconState(7, ORIGIN)
    with caplog.at_level("WARNING"):
        state.observe(reading_from(r, 5.0))
    assert state.rejected == 0 and state.beacon(5.0).fix == 0 and state.status(5.0) == "no fix"
    assert not caplog.records
    # and it does not hide the fix before it
    r.lat, r.lon = 45.0, -75.0
    state.observe(reading_from(r, 5.0))
    r.lat = r.lon = 0.0
    state.observe(reading_from(r, 5.5))
    assert state.beacon(5.5).fix == 1


# ------------------------------------------------------------------ the beacon on the wire

KEY = bytes(range(32))


@given(st.integers(0, 65534), st.integers(0, 3))
def test_beacon_with_accuracy_round_trips(centimetres, mode):
    beacon = UnitBeacon(101, 12.5, -3.25, 1, centimetres / 100, mode)
    frame = Signer(KEY, 101).seal(beacon)
    assert len(frame) == 92  # header 14, body 14, signature 64
    got = Verifier(KEY).decode(frame)
    assert isinstance(got, Frame) and got.message == beacon


def test_beacon_without_the_extension_keeps_the_old_layout():
    old = codec.encode(UnitBeacon(5, 1.0, 2.0, 1), 5, 1, 1_700_000_000_000)
    assert len(old) + SIG_SIZE == 89
    assert codec.decode(old).message == UnitBeacon(5, 1.0, 2.0, 1, None, 0)
    # unknown accuracy with a fix mode travels as 65535
    frame = codec.encode(UnitBeacon(5, 1.0, 2.0, 0, None, 1), 5, 1, 1_700_000_000_000)
    assert frame[-3:-1] == b"\xff\xff" and codec.decode(frame).message.accuracy_m is None
    # errors beyond the field saturate instead of failing
    huge = codec.encode(UnitBeacon(5, 1.0, 2.0, 1, 1e6, 3), 5, 1, 1_700_000_000_000)
    assert codec.decode(huge).message.accuracy_m == 655.34


@pytest.mark.parametrize("body_tail", [b"\x01", b"\x01\x02", b"\x01\x02\x03\x04"])
def test_beacon_of_a_wrong_length_is_rejected(body_tail):
    frame = codec.encode(UnitBeacon(5, 1.0, 2.0, 1), 5, 1, 1_700_000_000_000)
    assert isinstance(codec.decode(frame + body_tail), codec.Rejection)


def test_beacon_with_a_bad_fix_mode_is_rejected():
    frame = bytearray(codec.encode(UnitBeacon(5, 1.0, 2.0, 1, 1.0, 3), 5, 1, 1_700_000_000_000))
    frame[-1] = 4
    assert isinstance(codec.decode(bytes(frame)), codec.Rejection)
    with pytest.raises(codec.CodecError):
        codec.encode(UnitBeacon(5, 1.0, 2.0, 1, 1.0, 4), 5, 1, 1)
    with pytest.raises(codec.CodecError):
        codec.encode(UnitBeacon(5, 1.0, 2.0, 1, -1.0, 3), 5, 1, 1)


# ------------------------------------------------------------------ configuration

def minimal(**changes) -> dict:
    doc = {"unit_id": 101, "fleet": "f", "world": "field", "security": {"key_hex": "ab" * 16},
           "zenoh": {"connect": ["tcp/127.0.0.1:7447"]}}
    for key, value in changes.items():
        section, _, name = key.rpartition(".")
        (doc.setdefault(section, {}) if section else doc)[name] = value
    return doc


def test_example_configuration_loads_and_documents_every_key(tmp_path, monkeypatch):
    from comms.auth import Role, issue
    issue("demo", {101: Role.UNIT, 1: Role.ROVER}, tmp_path / "issued")
    for src, dst in (("unit-101.key", "unit.key"), ("roster.json", "roster.json"), ("authority.pub", "authority.pub")):
        (tmp_path / dst).write_bytes((tmp_path / "issued" / src).read_bytes())
    (tmp_path / "unit.key").chmod(0o600)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(tmp_path))
    config = load_config(EXAMPLE)
    assert config.unit_id == 101 and config.fleet == "demo" and config.zenoh.connect
    assert (config.gpsd.host, config.gpsd.port) == ("127.0.0.1", 2947)
    lines = EXAMPLE.read_text().splitlines()
    keys = [i for i, line in enumerate(lines) if re.match(r"^[a-z_]+ = ", line)]
    # every key the loader knows appears, except the bench keys and the absent radio
    known = {name for table in _SCHEMA.values() for name in table} - {"key_hex", "key_file"}
    assert {lines[i].split(" = ")[0] for i in keys} == known
    for i in keys:
        assert lines[i - 1].startswith("#"), f"undocumented key: {lines[i]}"


def test_defaults():
    config = parse_config(minimal())
    assert config.beacon_rate_hz == 1.0 and config.gpsd.fix_timeout_s == 3.0 and config.gpsd.max_accuracy_m == 0


@pytest.mark.parametrize("change, message", [
    ({"unit_idd": 1}, "unit_idd: unknown key"),
    ({"gpsd.hostname": "x"}, "gpsd.hostname: unknown key"),
    ({"radio.port": "x"}, "[radio]: unknown section"),
    ({"unit_id": "3"}, "unit_id: expected int"),
    ({"unit_id": 0}, "unit_id: must be in"),
    ({"unit_id": 0xFF00}, "unit_id: must be in"),
    ({"fleet": "a b"}, "fleet: fleet name"),
    ({"beacon_rate_hz": 0}, "beacon_rate_hz: must be > 0"),
    ({"beacon_rate_hz": float("nan")}, "beacon_rate_hz: must be > 0"),
    ({"beacon_rate_hz": 11}, "beacon_rate_hz: at most 10"),
    ({"gpsd.port": 0}, "gpsd.port: must be a port in 1..65535"),
    ({"gpsd.port": True}, "gpsd.port: expected int"),
    ({"gpsd.host": "a b"}, "gpsd.host"),
    ({"gpsd.fix_timeout_s": -1}, "gpsd.fix_timeout_s: must be > 0"),
    ({"gpsd.max_accuracy_m": -1}, "gpsd.max_accuracy_m: must be >= 0"),
    ({"zenoh.connect": ["nowhere"]}, "zenoh: not a zenoh endpoint"),
    ({"security.key_hex": "abc"}, "key_hex"),
    ({"xbee.baud": 115200}, "xbee.port: missing"),
    ({"xbee.port": "/dev/ttyUSB0", "xbee.speed": 1}, "xbee.speed: unknown key"),
])
def test_bad_configuration_names_the_key(change, message):
    with pytest.raises(SightlinkError, match=re.escape(message)):
        parse_config(minimal(**change), source="u.toml")


def test_xbee_alone_or_with_zenoh():
    doc = minimal(**{"xbee.port": "/dev/ttyUSB0", "xbee.baud": 57600})
    both = parse_config(doc)
    assert both.xbee.port == "/dev/ttyUSB0" and both.xbee.baud == 57600 and both.zenoh is not None
    del doc["zenoh"]
    assert parse_config(doc).zenoh is None


def test_a_transport_is_required():
    doc = minimal()
    del doc["zenoh"]
    with pytest.raises(SightlinkError, match=r"\[zenoh\]: missing"):
        parse_config(doc)


# ------------------------------------------------------------------ CLI

def run(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "unit.daemon", *args], capture_output=True, text=True,
                          timeout=60, env=env)


def test_cli_bad_config_is_one_line_and_exit_2(tmp_path):
    out = run("--config", str(tmp_path / "missing.toml"))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "no such file" in out.stderr
    bad = tmp_path / "unit.toml"
    bad.write_text('unit_id = 1\nfleet = "f"\nworld = "field"\nbeacon_rate = 2\n')
    out = run("--config", str(bad))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "beacon_rate: unknown key" in out.stderr
    bad.write_text("unit_id = [")
    out = run("--config", str(bad))
    assert out.returncode == 2 and "not valid TOML" in out.stderr and "Traceback" not in out.stderr


def test_cli_check_reports_the_origin(tmp_path):
    cfg = tmp_path / "unit.toml"
    cfg.write_text('unit_id = 4\nfleet = "f"\nworld = "field"\n[security]\nkey_hex = "' + "ab" * 16
                   + '"\n[zenoh]\nconnect = ["tcp/127.0.0.1:1"]\n')
    out = run("--config", str(cfg), "--check")
    origin = load_world("field").origin
    assert out.returncode == 0, out.stderr
    assert f"[{origin.lat}, {origin.lon}, {origin.alt}]" in out.stdout


# ------------------------------------------------------------------ systemd unit

@pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")
def test_systemd_unit_verifies_cleanly(tmp_path):
    assert unitfiles.verify_errors(unitfiles.for_this_machine(UNIT, tmp_path, "sightlink-unit")) == ""
    text = UNIT.read_text()
    for directive in ["Type=notify", "WatchdogSec=", "Restart=on-failure", "DynamicUser=yes",
                      "ProtectSystem=strict", "DevicePolicy=closed", "NoNewPrivileges=yes",
                      "SystemCallFilter=@system-service", "SystemCallErrorNumber=EPERM",
                      "LoadCredential=unit.key:", "--config /etc/sightlink/unit.toml"]:
        assert directive in text


@pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")
def test_systemd_unit_exposure_is_at_most_2(tmp_path):
    assert unitfiles.exposure(unitfiles.for_this_machine(UNIT, tmp_path, "sightlink-unit")) <= 2.0
