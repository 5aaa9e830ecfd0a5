"""comms.xbee_transport: real digi-xbee against the emulated modules of sim.radio on pseudo-terminals."""

from __future__ import annotations

import asyncio
import os
import threading

import pytest

from comms.auth import Signer, Verifier
from comms.codec import MAX_FRAME, RejectReason, Rejection
from comms.messages import Mode, UnitBeacon, VehicleState
from comms.transport import FleetKeys, Reply, TransportError
from comms.xbee_transport import (
    MAX_AIR_PAYLOAD, ModuleRefused, XBeeConfig, XBeeTransport, air_time,
)
from planning.errors import SightlinkError
from planning.loaders import world_from_geojson
from planning.world import World
from sim.radio import RadioConfig, RadioThread

KEYS = FleetKeys("t")
KEY = bytes(range(32))


def transport(radio: RadioThread, i: int, **config) -> XBeeTransport:
    return XBeeTransport(XBeeConfig(port=radio.ports[i], **config), KEYS)


async def until(predicate, seconds: float = 5.0) -> bool:
    for _ in range(int(seconds / 0.02)):
        if predicate():
            return True
        await asyncio.sleep(0.02)
    return predicate()


def state(vehicle: int, x: float, y: float) -> VehicleState:
    return VehicleState(vehicle_id=vehicle, x=x, y=y, yaw_deg=0.0, mode=Mode.HOLD, armed=False)


def test_publish_subscribe_and_request_reply():
    async def run(radio):
        a, b, c = (transport(radio, i) for i in range(3))
        for t in (a, b, c):
            await t.open()
        loop_thread = threading.get_ident()
        got = {name: [] for name in "bc"}
        for name, t in (("b", b), ("c", c)):
            t.subscribe(KEYS.state("*"), lambda k, d, n=name: got[n].append((k, d, threading.get_ident() == loop_thread)))
        calls = []

        async def handler(key: str, payload: bytes) -> Reply | None:
            calls.append(payload)
            if payload == b"silent":
                return None
            if payload == b"bad":
                return Reply(b"no", ok=False)
            await asyncio.sleep(0.01)
            return Reply(payload[::-1])

        b.serve(KEYS.order(3), handler)
        await a.publish(KEYS.state(9), b"\x01\x02")  # a's module now belongs to vehicle 9
        await b.publish(KEYS.state(3), b"\x03")  # and b's to vehicle 3: a learns its address
        await until(lambda: got["b"] and len(got["c"]) == 2)
        answers = await a.request(KEYS.order(3), b"abc", timeout=2.0)
        errors = await a.request(KEYS.order(3), b"bad", timeout=2.0)
        silent = await a.request(KEYS.order(3), b"silent", timeout=2.0)
        nobody = await a.request(KEYS.order(4), b"abc", timeout=0.3)
        wildcard = await a.request(KEYS.prefix + "/vehicle/*/order", b"xyz", timeout=0.5)
        with pytest.raises(TransportError, match="carries only"):
            await a.publish("sightlink/@v1/other/vehicle/1/state", b"x")
        with pytest.raises(TransportError, match="carries only"):
            await a.publish(KEYS.prefix + "/vehicle/1/colour", b"x")
        stats = a.stats(), b.stats()
        for t in (a, b, c):
            await t.close()
        return got, answers, errors, silent, nobody, wildcard, calls, stats

    with RadioThread(RadioConfig(modules=3)) as radio:
        got, answers, errors, silent, nobody, wildcard, calls, (sa, sb) = asyncio.run(run(radio))
        radio_stats = radio.stats()
    assert got["b"] == [("sightlink/@v1/t/vehicle/9/state", b"\x01\x02", True)]
    assert [(k, d) for k, d, _ in got["c"]] == [("sightlink/@v1/t/vehicle/9/state", b"\x01\x02"),
                                                ("sightlink/@v1/t/vehicle/3/state", b"\x03")]
    assert answers == [Reply(b"cba", True)]
    assert errors == [Reply(b"no", False)]
    assert silent == [] and nobody == []
    assert wildcard == [Reply(b"zyx", True)]
    assert calls == [b"abc", b"bad", b"silent", b"xyz"]  # every request reached the handler once
    # the sender's air-time account agrees with the channel's
    assert sa.air_time_s + sb.air_time_s == pytest.approx(radio_stats.air_time_s, rel=1e-6)
    assert sa.sent + sb.sent == radio_stats.transmitted


def walled_world() -> World:
    # a 100 m square with a wall across the middle of its east half
    return world_from_geojson({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"role": "boundary"},
         "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]}},
        {"type": "Feature", "properties": {"role": "obstacle"},
         "geometry": {"type": "Polygon", "coordinates": [[[60, 45], [90, 45], [90, 55], [60, 55], [60, 45]]]}},
    ]})


def test_broadcast_reaches_the_modules_in_sight_only():
    # module 0 is a rover whose position comes from its own state frames; 1 and 2 see (75, 20),
    # 3 sits behind the wall at (75, 80); 4 is out of range
    world = walled_world()
    config = RadioConfig(modules=5, world=world, range=70.0, at={1: (20.0, 20.0), 2: (40.0, 50.0),
                                                              3: (75.0, 80.0), 4: (10.0, 95.0)})
    signer = Signer(KEY, 7)

    async def run(radio):
        ts = [transport(radio, i) for i in range(5)]
        for t in ts:
            await t.open()
        heard = {i: [] for i in range(1, 5)}
        for i in range(1, 5):
            ts[i].subscribe(KEYS.state("*"), lambda k, d, i=i: heard[i].append(Verifier(KEY).decode(d).message))
        await ts[0].publish(KEYS.state(7), signer.seal(state(7, 75.0, 20.0)))
        await asyncio.sleep(0.3)
        first = {i: [(m.x, m.y) for m in v] for i, v in heard.items()}
        for v in heard.values():
            v.clear()
        # the rover drives round the wall: now 3 sees it, 1 no longer does (range)
        await ts[0].publish(KEYS.state(7), signer.seal(state(7, 95.0, 80.0)))
        await asyncio.sleep(0.3)
        second = {i: [(m.x, m.y) for m in v] for i, v in heard.items()}
        for t in ts:
            await t.close()
        return first, second

    with RadioThread(config) as radio:
        first, second = asyncio.run(run(radio))
    assert first == {1: [(75.0, 20.0)], 2: [(75.0, 20.0)], 3: [], 4: []}
    assert second == {1: [], 2: [(95.0, 80.0)], 3: [(95.0, 80.0)], 4: []}


@pytest.mark.slow
def test_loss_is_survived_by_retries():
    async def run(radio, retries: int, timeout: float, n: int = 40):
        a, b = transport(radio, 0, retries=retries), transport(radio, 1, retries=retries)
        await a.open()
        await b.open()
        calls = []

        async def echo(key, payload):
            calls.append(payload)
            return Reply(payload)

        b.serve(KEYS.order(2), echo)
        answered = 0
        for k in range(n):
            replies = await a.request(KEYS.order(2), b"%d" % k, timeout=timeout)
            answered += replies == [Reply(b"%d" % k)]
        stats = a.stats(), b.stats()
        await a.close()
        await b.close()
        return answered, calls, stats

    # a slow link (30 ms each way): a request whose ack was lost is sent again before its reply is back
    with RadioThread(RadioConfig(modules=2, loss=0.3, latency_s=0.03, seed=5)) as radio:
        with_retries, calls, (sa, sb) = asyncio.run(run(radio, retries=4, timeout=1.0))
        without, _, _ = asyncio.run(run(radio, retries=0, timeout=0.2))
    assert with_retries >= 38
    assert without <= 34
    assert sa.retries > 0 and sa.tx_failures > 0
    # a request repeated after a lost reply is answered from memory, not handled again
    assert len(calls) == len(set(calls)) and sb.duplicates > 0


def test_a_module_whose_np_is_too_small_is_refused_and_larger_frames_go_in_fragments():
    from comms.xbee_transport import MIN_NP

    async def run(radio):
        small = transport(radio, 1)
        with pytest.raises(ModuleRefused, match=f"NP is 8 bytes but fragments need at least {MIN_NP}"):
            await small.open()
        assert not small.module_up()
        await small.close()
        # opened anyway on request: a frame that needs more than 15 fragments is refused and counted
        lax = transport(radio, 1, check_np=False)
        await lax.open()
        with pytest.raises(TransportError, match="fragments at NP 8"):
            await lax.publish(KEYS.beacon(1), bytes(MAX_FRAME))
        lax_stats = lax.stats()
        await lax.close()
        # a largest frame crosses a module of NP 60 in fragments and arrives whole, unchanged
        a, b = transport(radio, 2), transport(radio, 0)
        await a.open()
        await b.open()
        got = []
        b.subscribe(KEYS.beacon("*"), lambda k, d: got.append(d))
        frame = os.urandom(MAX_FRAME)
        await a.publish(KEYS.beacon(3), frame)
        await asyncio.sleep(0.3)
        sa, sb = a.stats(), b.stats()
        await a.close()
        await b.close()
        return lax_stats, got, frame, sa, sb

    assert MAX_AIR_PAYLOAD == MAX_FRAME + 4 == 122
    with RadioThread(RadioConfig(modules=3, np_of={1: 8, 2: 60})) as radio:
        lax_stats, got, frame, sa, sb = asyncio.run(run(radio))
    assert lax_stats.sent == 0 and lax_stats.dropped_tx == 1
    assert got == [frame] and sa.fragments_sent == 3 and sb.reassembled == 1


def test_fragments_are_put_back_together_in_bounded_memory():
    from comms.xbee_transport import FRAGMENT_PENDING, Fragments, fragment
    data = os.urandom(122)
    pieces = fragment(data, 40, 5)
    assert len(pieces) == 4 and all(len(p) <= 40 for p in pieces)
    f = Fragments()
    # out of order, interleaved with another sender's payload under the same number
    other = fragment(os.urandom(100), 40, 5)
    assert f.add(b"A", pieces[2], 0.0) is None and f.add(b"B", other[0], 0.0) is None
    assert f.add(b"A", pieces[0], 0.0) is None and f.add(b"A", pieces[1], 0.1) is None
    assert f.add(b"A", pieces[3], 0.2) == data
    # a flood of first fragments from one sender keeps at most FRAGMENT_PENDING of its own,
    # and B's incomplete payload survives it
    for n in range(100):
        f.add(b"A", fragment(os.urandom(100), 40, n)[0], 0.3)
    assert sum(1 for k in f._pending if k[0] == b"A") == FRAGMENT_PENDING
    assert f.add(b"B", other[1], 0.4) is None and f.add(b"B", other[2], 0.5) is not None
    # an incomplete payload is forgotten after the timeout
    f.add(b"C", pieces[0], 1.0)
    assert f.add(b"C", pieces[1], 10.0) is None and (b"C", 5) in f._pending and len(f._pending) == 1


def test_the_port_vanishes_and_the_transport_reopens_it():
    async def run(radio):
        a, b = transport(radio, 0, reopen_s=0.1), transport(radio, 1, reopen_s=0.1)
        await a.open()
        await b.open()
        b.serve(KEYS.order(2), lambda k, p: _echo(p))
        before = await a.request(KEYS.order(2), b"one", timeout=2.0)
        radio.unplug(1, down_s=0.8)
        down = await until(lambda: not b.module_up(), 3.0)
        with pytest.raises(TransportError, match="down"):
            await b.publish(KEYS.state(2), b"x")
        lost = await a.request(KEYS.order(2), b"two", timeout=0.3)
        up = await until(b.module_up, 5.0)
        after = await a.request(KEYS.order(2), b"three", timeout=2.0)
        stats = b.stats()
        await a.close()
        await b.close()
        return before, down, lost, up, after, stats

    with RadioThread(RadioConfig(modules=2)) as radio:
        before, down, lost, up, after, stats = asyncio.run(run(radio))
    assert before == [Reply(b"one")] and after == [Reply(b"three")]
    assert down and up and lost == []
    assert stats.reopens == 1 and stats.dropped_tx >= 1


@pytest.mark.slow
def test_a_module_that_stops_answering_is_reopened():
    async def run(radio):
        t = transport(radio, 0, tx_timeout_s=0.2, at_timeout_s=0.3, reopen_s=0.2)
        await t.open()
        radio.freeze(0, 1.5)
        for _ in range(3):
            await t.publish(KEYS.state(1), b"x")  # no transmit status comes back
        # a publish does not wait for its status; three missed in a row take the module down
        down = await until(lambda: not t.module_up(), 3.0)
        up = await until(t.module_up, 8.0)
        await t.publish(KEYS.state(1), b"y")
        await until(lambda: t.stats().statuses, 2.0)
        stats = t.stats()
        await t.close()
        return down, up, stats

    with RadioThread(RadioConfig(modules=2)) as radio:
        down, up, stats = asyncio.run(run(radio))
    assert down and up
    assert stats.reopens == 1 and stats.tx_failures == 3 and stats.statuses == {0: 1}


async def _echo(payload: bytes) -> Reply:
    return Reply(payload)


def test_a_port_that_is_absent_at_open_is_waited_for(tmp_path):
    async def run():
        t = XBeeTransport(XBeeConfig(port=str(tmp_path / "nothing"), reopen_s=0.1), KEYS)
        await t.open()  # no module yet: not an error for a daemon
        up = t.module_up()
        await asyncio.sleep(0.3)
        await t.close()
        return up

    assert asyncio.run(run()) is False


def test_forged_and_malformed_frames_are_counted_and_dropped():
    from digi.xbee.devices import DigiMeshDevice

    signer, forger = Signer(KEY, 5), Signer(bytes(32), 5)

    async def run(radio):
        rover = transport(radio, 1)
        await rover.open()
        verifier = Verifier(KEY)
        accepted = []

        def on_beacon(key: str, data: bytes) -> None:
            frame = verifier.decode(data)
            if not isinstance(frame, Rejection):
                accepted.append(frame.message)

        rover.subscribe(KEYS.beacon("*"), on_beacon)
        # module 0 is driven by plain digi-xbee, as an intruder with its own radio would
        raw = DigiMeshDevice(radio.ports[0], 115200)
        await asyncio.to_thread(raw.open)
        genuine = signer.seal(UnitBeacon(5, 10.0, 20.0, 3))
        forged = forger.seal(UnitBeacon(5, 99.0, 99.0, 3))
        tampered = bytearray(genuine)
        tampered[16] ^= 1
        head = b"\x04\x05\x00"  # publish, kind 4 (unit beacon), id 5
        from comms.xbee_transport import fragment
        payloads = (head + genuine, head + forged, head + bytes(tampered), head + genuine, b"\xdf\x00", b"\x1f")
        for n, data in enumerate(payloads):
            for piece in fragment(data, 73, n):  # the intruder's radio has the same NP as everyone's
                await asyncio.to_thread(raw.send_data_broadcast, piece)
        await until(lambda: rover.stats().dropped_rx == 2 and verifier.rejected == 3)
        await asyncio.to_thread(raw.close)
        stats = rover.stats()
        await rover.close()
        return accepted, verifier, stats

    with RadioThread(RadioConfig(modules=2)) as radio:
        accepted, verifier, stats = asyncio.run(run(radio))
    assert accepted == [UnitBeacon(5, 10.0, 20.0, 3)]
    assert verifier.counts == {RejectReason.BAD_SIGNATURE: 2, RejectReason.REPLAY: 1}
    assert stats.dropped_rx == 2  # the two payloads that are no air frame


def test_configuration_keys_are_checked():
    config = XBeeConfig.from_table({"port": "/dev/ttyUSB0", "retries": 3, "addresses": {"vehicle/3": "0013A20041000003"}})
    assert config.retries == 3 and config.address_book == {("vehicle", 3): bytes.fromhex("0013A20041000003")}
    for table, message in [({}, "xbee.port: missing"), ({"port": "p", "colour": 1}, "xbee.colour: unknown key"),
                           ({"port": "p", "retries": -1}, "xbee.retries"), ({"port": "p", "baud": "fast"}, "xbee.baud"),
                           ({"port": "p", "addresses": {"rover/1": "00"}}, "vehicle/<id>"),
                           ({"port": "p", "addresses": {"unit/1": "00"}}, "16 hex digits"),
                           ({"port": "p", "tx_timeout_s": float("nan")}, "xbee.tx_timeout_s"),
                           ({"port": "p", "check_np": "yes"}, "xbee.check_np")]:
        with pytest.raises(SightlinkError, match=message) as info:
            XBeeConfig.from_table(table, source="rover.toml")
        assert str(info.value).startswith("rover.toml: ") and "\n" not in str(info.value)


def test_air_time_is_the_byte_count_at_the_bitrate():
    # 70-byte payload + 39 bytes of framing at 250 kbit/s; a unicast adds its 11-byte ack
    assert air_time(70) == pytest.approx(109 * 8 / 250_000)
    assert air_time(70, unicast=True, attempts=2) == pytest.approx(2 * 120 * 8 / 250_000)
    assert os.path.exists("/dev/ptmx")


def test_a_ground_station_order_crosses_the_radio_in_signed_parts():
    from comms.codec import Reassembler
    from comms.fleet import FleetClient
    from comms.messages import OrderAck, OrderPart, RelocationOrder

    async def run(radio):
        gs, rover = transport(radio, 0), transport(radio, 1)
        await gs.open()
        await rover.open()
        from comms.auth import fleet_key
        # bench mode: every member's key derived from the master KEY; orders signed by the ground station
        secret = fleet_key(KEY)
        signer, verifier, parts = Signer(secret, 3), Verifier(secret), Reassembler()
        orders = []

        async def on_order(key: str, payload: bytes) -> Reply:
            frame = verifier.decode(payload)
            if isinstance(frame, Rejection):
                return Reply(frame.reason.value.encode(), ok=False)
            part = frame.message
            assert isinstance(part, OrderPart)
            done = parts.add(frame.sender, part, frame.timestamp_ms)
            if isinstance(done, RelocationOrder):
                orders.append(done)
            return Reply(signer.seal(OrderAck(part.order_id, 3, part.part + 1, part.parts,
                                              isinstance(done, RelocationOrder))))

        rover.serve(KEYS.order(3), on_order)
        await rover.publish(KEYS.state(3), signer.seal(state(3, 1.0, 1.0)))
        await asyncio.sleep(0.1)
        client = FleetClient(gs, KEYS, KEY)
        waypoints = [(float(k), 2.0 * k) for k in range(7)]  # three parts of at most three
        outcome = await client.send_order(3, waypoints, wait=False, reply_timeout=3.0)
        sealed = client.last_frames[0]
        # one bit of the signature flipped: setting its last byte instead would leave it
        # unchanged one time in 256, and the rover would rightly call that a replay
        forged = await client.send_raw(3, sealed[:-1] + bytes([sealed[-1] ^ 0x01]), timeout=2.0)
        sizes = [len(f) for f in client.last_frames]
        stats = gs.stats()
        await gs.close()
        await rover.close()
        return outcome, orders, forged, sizes, stats

    with RadioThread(RadioConfig(modules=2)) as radio:
        outcome, orders, forged, sizes, stats = asyncio.run(run(radio))
    assert outcome.status == "accepted"
    assert max(sizes) == 116  # a full order part (38-byte body, 64-byte signature): two radio fragments
    assert len(orders) == 1 and orders[0].waypoints == tuple((float(k), 2.0 * k) for k in range(7))
    assert forged == [Reply(b"bad signature", ok=False)]
    assert stats.tx_failures == 0 and stats.dropped_tx == 0
