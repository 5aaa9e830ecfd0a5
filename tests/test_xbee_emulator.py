"""sim.radio (the XBee emulator) and the air header of comms.xbee_transport."""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import re
import signal
import struct
import subprocess
import sys
import time

import pytest
import serial
from hypothesis import given, settings, strategies as st

from comms.auth import Signer
from comms.messages import UnitBeacon
from comms.transport import FleetKeys, TransportError
from comms.xbee_transport import (
    KEY_KINDS, WILDCARD_ID, AirFrame, Role, XBeeConfig, XBeeTransport, decode_air, encode_air, key_intersects,
    key_of, parse_key,
)
from sim.radio import RadioConfig, RadioThread, Trace, api_frame
from tests.test_xbee_transport import walled_world

KEYS = FleetKeys("e")
KEY = bytes(range(32))


@given(st.sampled_from(list(Role)), st.sampled_from(sorted(KEY_KINDS.values())), st.integers(0, 0xFFFF),
       st.integers(0, 255), st.binary(max_size=70))
def test_air_frames_round_trip(role, kind, ident, token, payload):
    frame = decode_air(encode_air(role, kind, ident, payload, token))
    if role == Role.PUBLISH and ident == WILDCARD_ID:
        assert frame is None  # nobody publishes on a wildcard
    else:
        assert frame == AirFrame(role, kind, ident, None if role == Role.PUBLISH else token, payload)
        assert len(encode_air(role, kind, ident, payload, token)) - len(payload) == (3 if role == Role.PUBLISH else 4)


@given(st.binary(max_size=8))
def test_decoding_random_bytes_never_raises(data):
    decode_air(data)


@given(st.sampled_from(sorted(KEY_KINDS.values())), st.integers(0, WILDCARD_ID - 1))
def test_keys_map_to_kind_and_id_and_back(kind, ident):
    key = key_of(KEYS, kind, ident)
    assert parse_key(KEYS, key) == (kind, ident)
    entity, leaf = next(name for name, code in KEY_KINDS.items() if code == kind)
    assert key == f"sightlink/@v1/e/{entity}/{ident}/{leaf}"


def test_keys_the_radio_cannot_carry_are_refused():
    for key in ("sightlink/@v1/other/vehicle/1/state", "sightlink/@v1/e/vehicle/x/state",
                "sightlink/@v1/e/vehicle/65535/state", "sightlink/@v1/e/vehicle/1/state/more", "state"):
        with pytest.raises(TransportError):
            parse_key(KEYS, key)
    assert parse_key(KEYS, "sightlink/@v1/e/vehicle/*/order", wildcard=True) == (2, WILDCARD_ID)


CHUNKS = ["a", "b", "*", "**"]


def _matches(expr: tuple[str, ...], key: tuple[str, ...]) -> bool:
    """Does the concrete `key` match `expr` (`*` one chunk, `**` any number of chunks)?"""
    if not expr:
        return not key
    if expr[0] == "**":
        return _matches(expr[1:], key) or bool(key) and _matches(expr, key[1:])
    return bool(key) and expr[0] in ("*", key[0]) and _matches(expr[1:], key[1:])


@settings(max_examples=300)
@given(st.lists(st.sampled_from(CHUNKS), min_size=1, max_size=3), st.lists(st.sampled_from(CHUNKS), min_size=1, max_size=3))
def test_key_intersection_agrees_with_brute_force(a, b):
    # reference: some concrete key over {a, b} matches both (a witness needs at most 6 chunks)
    keys = (k for n in range(1, 7) for k in itertools.product("ab", repeat=n))
    expected = any(_matches(tuple(a), k) and _matches(tuple(b), k) for k in keys)
    assert key_intersects("/".join(a), "/".join(b)) == expected


def _read_frame(port: serial.Serial) -> bytes:
    head = port.read(3)
    assert head[:1] == b"\x7e", head
    (length,) = struct.unpack(">H", head[1:])
    body = port.read(length + 1)
    assert (sum(body) & 0xFF) == 0xFF
    return body[:-1]


def test_the_emulator_speaks_the_api_frames():
    with RadioThread(RadioConfig(modules=2, np_of={1: 80})) as radio:
        with serial.Serial(radio.ports[1], 115200, timeout=2) as port:
            port.write(b"\x7e\x00\x04\x08\x01NP\x00")  # a bad checksum: ignored
            port.write(api_frame(b"\x08\x02NP"))
            assert _read_frame(port) == b"\x88\x02NP\x00\x00\x50"
            port.write(api_frame(b"\x08\x03ZZ"))
            assert _read_frame(port) == b"\x88\x03ZZ\x02"  # unknown: invalid command
            port.write(api_frame(b"\x08\x04NIrelay"))
            port.write(api_frame(b"\x08\x05NI"))
            assert _read_frame(port) == b"\x88\x04NI\x00"
            assert _read_frame(port) == b"\x88\x05NI\x00relay"
            # unicast to module 0, then to an address no module has
            to0 = bytes.fromhex(radio.addresses[0])
            with serial.Serial(radio.ports[0], 115200, timeout=2) as other:
                port.write(api_frame(b"\x10\x06" + to0 + b"\xff\xfe\x00\x00hello"))
                assert _read_frame(port) == b"\x8b\x06\xff\xfe\x00\x00\x00"
                assert _read_frame(other) == b"\x90" + bytes.fromhex(radio.addresses[1]) + b"\xff\xfe\x01hello"
            port.write(api_frame(b"\x10\x07" + bytes(8) + b"\xff\xfe\x00\x00hello"))
            assert _read_frame(port) == b"\x8b\x07\xff\xfe\x00\x25\x00"  # route not found
            port.write(api_frame(b"\x10\x08" + to0 + b"\xff\xfe\x00\x00" + bytes(81)))
            assert _read_frame(port) == b"\x8b\x08\xff\xfe\x00\x74\x00"  # larger than NP


def test_trace_positions_are_interpolated(tmp_path):
    path = tmp_path / "trace.csv"
    path.write_text("t,kind,id,x,y\n0,unit,5,0,0\n10,unit,5,10,20\n# a comment\n5,vehicle,1,3,3\n")
    trace = Trace.load(path)
    assert trace.position(("unit", 5), -1.0) == (0.0, 0.0)
    assert trace.position(("unit", 5), 2.5) == (2.5, 5.0)
    assert trace.position(("unit", 5), 99.0) == (10.0, 20.0)
    assert trace.position(("vehicle", 1), 0.0) == (3.0, 3.0)
    assert trace.position(("unit", 6), 0.0) is None


def _cli(*args: str, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    return subprocess.Popen([sys.executable, "-m", "sim.cli", "radio", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kwargs)


def test_the_radio_command_follows_a_trace_through_the_world(tmp_path):
    world = tmp_path / "world.geojson"
    world.write_text(json.dumps(walled_world().to_geojson()))
    trace = tmp_path / "trace.csv"
    trace.write_text("0,unit,5,75,20\n1000,unit,5,75,20\n")
    # module 0 belongs to unit 5; 1 sees (75, 20), 2 is behind the wall. The unit's beacons claim
    # (95, 80), next to module 2: the trace, the truth, wins over what the unit says
    proc = _cli("--modules", "3", "--world", str(world), "--range", "70", "--trace", str(trace),
                "--bind", "0=unit:5", "--at", "1=20,20", "--at", "2=75,80", "--dir", str(tmp_path / "ports"))
    try:
        ready = json.loads(proc.stdout.readline())
        ports = [m["port"] for m in ready["modules"]]
        assert [m["module"] for m in ready["modules"]] == [0, 1, 2]

        async def run():
            ts = [XBeeTransport(XBeeConfig(port=p), KEYS) for p in ports]
            for t in ts:
                await t.open()
            heard = {1: 0, 2: 0}
            for i in (1, 2):
                ts[i].subscribe(KEYS.beacon("*"), lambda k, d, i=i: heard.__setitem__(i, heard[i] + 1))
            signer = Signer(KEY, 5)
            for _ in range(3):
                await ts[0].publish(KEYS.beacon(5), signer.seal(UnitBeacon(5, 95.0, 80.0, 3)))
            await asyncio.sleep(0.3)
            for t in ts:
                await t.close()
            return heard

        heard = asyncio.run(run())
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert heard == {1: 3, 2: 0}
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])["stats"]
    # radio packets: each signed frame crosses in two fragments at NP 73
    assert stats["transmitted"] == 6 and stats["delivered"] == 6 and stats["out_of_reach"] == 6


@pytest.mark.parametrize("args, message", [
    (["--loss", "1.5"], "--loss"),
    (["--trace", "/nonexistent.csv"], "no such file"),
    (["--at", "7=1,2"], "module 7 does not exist"),
    (["--at", "0=1,nan"], "must be finite"),
    (["--bind", "0=rover:1"], "--bind"),
    (["--link", "logdistance"], "needs a --world"),
    (["--world", "/nonexistent.geojson"], "no such file"),
])
def test_bad_input_is_one_line_and_exit_2(args, message, capsys):
    from sim.cli import main

    assert main(["radio", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_broken_trace_file_is_one_line_and_exit_2(tmp_path):
    trace = tmp_path / "trace.csv"
    trace.write_text("0,unit,5,75\n")
    proc = _cli("--trace", str(trace))
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "expected t,kind,id,x,y" in err and len(err.strip().splitlines()) == 1


def test_logdistance_reach_follows_the_link_budget():
    from planning.loaders import world_from_geojson

    # budget 124 dB (20 dBm + 4 dB − (−100 dBm)); loss 40 + 25·log10(d) + 1 dB per metre of wall:
    # open field reaches to 10^(84/25) ≈ 2291 m; a 100 m thick wall costs 100 dB
    world = world_from_geojson({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"role": "boundary"},
         "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [3000, 0], [3000, 3000], [0, 3000], [0, 0]]]}},
        {"type": "Feature", "properties": {"role": "obstacle"},
         "geometry": {"type": "Polygon", "coordinates": [[[1000, 0], [1100, 0], [1100, 1000], [1000, 1000], [1000, 0]]]}},
    ]})
    at = {0: (500.0, 500.0), 1: (1500.0, 500.0), 2: (500.0, 2000.0), 3: (500.0, 2850.0), 4: (600.0, 500.0)}
    with RadioThread(RadioConfig(modules=5, world=world, link="logdistance", at=at)) as radio:
        net = radio.network
        reach = radio.call(lambda: net._reach(net.modules[0], net.modules[1:]))
    assert reach == [False, True, False, True]


def test_the_channel_carries_one_frame_at_a_time_at_its_bitrate():
    # at 1 kbit/s a 70-byte payload takes (39 + 70)·8 ms = 0.872 s on air; with a 1 s backlog
    # the channel takes two of a burst of ten and refuses the rest with status 0x32
    from comms.xbee_transport import TX_RESOURCE_ERROR, air_time

    async def run(radio):
        a = XBeeTransport(XBeeConfig(port=radio.ports[0], tx_timeout_s=5.0, bitrate=1000, window=10), KEYS)
        b = XBeeTransport(XBeeConfig(port=radio.ports[1]), KEYS)
        await a.open()
        await b.open()
        got = []
        b.subscribe(KEYS.beacon("*"), lambda k, d: got.append(d))
        await asyncio.gather(*(a.publish(KEYS.beacon(1), bytes([k]) * 67) for k in range(10)))
        for _ in range(100):  # a publish does not wait for its transmit status: the ten come later
            if sum(a.stats().statuses.values()) == 10:
                break
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)
        stats = a.stats()
        await a.close()
        await b.close()
        return got, stats

    with RadioThread(RadioConfig(modules=2, bitrate=1000, backlog_s=1.0)) as radio:
        got, stats = asyncio.run(run(radio))
        channel = radio.stats()
    assert stats.statuses == {0: 2, TX_RESOURCE_ERROR: 8}
    assert len(got) == 2 and channel.congested == 8
    assert channel.air_time_s == pytest.approx(2 * air_time(70, bitrate=1000))
    assert stats.air_time_s == pytest.approx(channel.air_time_s)  # refused frames took no air time
