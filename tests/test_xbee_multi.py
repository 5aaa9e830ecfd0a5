"""comms.multi_transport: Zenoh on loopback and XBee through the emulator at once, each message once."""

from __future__ import annotations

import asyncio

from hypothesis import given, settings, strategies as st

from comms.auth import Signer, Verifier
from comms.codec import Rejection
from comms.messages import UnitBeacon
from comms.multi_transport import Deduplicator, MultiTransport, identity
from comms.transport import FleetKeys, Reply
from comms.xbee_transport import XBeeConfig, XBeeTransport
from comms.zenoh_transport import ZenohSettings, ZenohTransport
from helpers import connected, free_port
from sim.radio import RadioConfig, RadioThread

KEYS = FleetKeys("m")
KEY = bytes(range(32))


def test_a_message_over_zenoh_and_xbee_is_handled_once():
    async def run(radio):
        port = free_port()
        za = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
        zb = ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
        xa = XBeeTransport(XBeeConfig(port=radio.ports[0]), KEYS)
        xb = XBeeTransport(XBeeConfig(port=radio.ports[1]), KEYS)
        unit, rover = MultiTransport([za, xa]), MultiTransport([zb, xb])
        await unit.open()
        await rover.open()
        await connected(za, zb)
        verifier = Verifier(KEY)  # one verifier: a second copy would count as a replay
        beacons, raw = [], []
        rover.subscribe(KEYS.beacon("*"), lambda k, d: beacons.append(verifier.decode(d)))
        xb.subscribe(KEYS.beacon("*"), lambda k, d: raw.append("xbee"))
        zb.subscribe(KEYS.beacon("*"), lambda k, d: raw.append("zenoh"))
        calls = []

        async def handler(key, payload):
            calls.append(payload)
            await asyncio.sleep(0.05)  # the second copy arrives while the first is handled
            return Reply(b"ack:" + payload)

        rover.serve(KEYS.order(4), handler)
        await xb.publish(KEYS.state(4), b"")  # the unit's radio learns the rover's address
        await asyncio.sleep(0.5)  # zenoh declarations propagate
        signer = Signer(KEY, 8)
        for k in range(5):
            await unit.publish(KEYS.beacon(8), signer.seal(UnitBeacon(8, float(k), 0.0, 3)))
        await asyncio.sleep(0.5)
        replies = await unit.request(KEYS.order(4), b"go", timeout=2.0)
        # the radio goes away: messages still come over zenoh alone
        radio.unplug(0)
        for _ in range(100):
            if not xa.module_up():
                break
            await asyncio.sleep(0.05)
        await unit.publish(KEYS.beacon(8), signer.seal(UnitBeacon(8, 9.0, 0.0, 3)))
        alone = await unit.request(KEYS.order(4), b"again", timeout=2.0)
        await asyncio.sleep(0.3)
        duplicates = rover.duplicates
        await unit.close()
        await rover.close()
        return beacons, raw, replies, alone, calls, verifier, duplicates

    with RadioThread(RadioConfig(modules=2)) as radio:
        beacons, raw, replies, alone, calls, verifier, duplicates = asyncio.run(run(radio))
    assert [b.message.x for b in beacons if not isinstance(b, Rejection)] == [0.0, 1.0, 2.0, 3.0, 4.0, 9.0]
    assert verifier.rejected == 0
    assert raw.count("xbee") == 5 and raw.count("zenoh") == 6  # both networks carried them
    assert replies == [Reply(b"ack:go")] and alone == [Reply(b"ack:again")]
    assert calls == [b"go", b"again"]
    assert duplicates >= 6  # five beacons and a request came twice


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(0, 30), max_size=200), st.integers(1, 16))
def test_deduplicator_remembers_exactly_the_recent_window(items, capacity):
    # reference: an identity is a repeat iff it is among the last `capacity` distinct entries kept
    seen = Deduplicator(capacity=capacity, ttl_s=1e9)
    kept: list[bytes] = []
    for i, item in enumerate(items):
        ident = identity("k", bytes([item]))
        expected = ident not in kept
        assert seen.first(ident, now=float(i)) == expected
        if expected:
            kept.append(ident)
            kept = kept[-capacity:]
        assert len(seen) <= capacity


def test_deduplicator_forgets_after_its_time():
    seen = Deduplicator(capacity=10, ttl_s=5.0)
    assert seen.first(b"a", now=0.0) and not seen.first(b"a", now=4.0)
    assert seen.first(b"a", now=6.0)
    # identity covers the whole frame: a forged copy with the same header does not shadow it
    assert identity("k", b"header" + b"tag1") != identity("k", b"header" + b"tag2")
    assert identity("k1", b"x") != identity("k2", b"x")


def test_a_daemon_gets_zenoh_xbee_or_both():
    import pytest

    from comms.multi_transport import fleet_transport, part
    from comms.transport import TransportError

    zenoh, xbee = ZenohSettings(listen=("tcp/127.0.0.1:1",)), XBeeConfig(port="/dev/ttyUSB0")
    assert isinstance(fleet_transport("f", zenoh=zenoh), ZenohTransport)
    only = fleet_transport("f", xbee=xbee)
    assert isinstance(only, XBeeTransport) and part(only, XBeeTransport) is only
    both = fleet_transport("f", zenoh=zenoh, xbee=xbee)
    assert isinstance(both, MultiTransport) and [type(t) for t in both.transports] == [ZenohTransport, XBeeTransport]
    assert part(both, XBeeTransport) is both.transports[1] and part(only, ZenohTransport) is None
    with pytest.raises(TransportError, match="no transport"):
        fleet_transport("f")


def test_a_radio_that_holds_its_frames_does_not_hold_back_zenoh():
    """The radio module stops answering (no transmit status: its buffer stays full): every
    message still goes out over Zenoh at once, publish returning before a single status came
    back, and the radio's share waits in a bounded backlog (the rest counted as behind)."""
    async def run(radio):
        port = free_port()
        za = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
        zb = ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
        xa = XBeeTransport(XBeeConfig(port=radio.ports[0], window=2, tx_timeout_s=30.0), KEYS)
        sender = MultiTransport([za, xa], backlog=4)
        await sender.open()
        await zb.open()
        await connected(za, zb)
        got = []
        zb.subscribe(KEYS.beacon("*"), lambda k, d: got.append(d))
        await asyncio.sleep(0.5)  # zenoh declarations propagate
        radio.freeze(0, 60.0)
        for k in range(40):
            await sender.publish(KEYS.beacon(8), bytes([k]))
        statuses = dict(xa.stats().statuses)
        for _ in range(100):
            if len(got) == 40:
                break
            await asyncio.sleep(0.05)
        behind = sender.behind["XBeeTransport"]
        await sender.close()
        await zb.close()
        return got, statuses, behind

    with RadioThread(RadioConfig(modules=2)) as radio:
        got, statuses, behind = asyncio.run(run(radio))
    assert got == [bytes([k]) for k in range(40)]
    assert statuses == {}  # not one transmit status came back while the forty went out
    # taken by the radio: the window's two once written, and a backlog of four unfinished
    assert 40 - 2 - 4 <= behind <= 40 - 4
