"""comms.zenoh_transport: two real Zenoh sessions on loopback, explicit endpoints only."""

from __future__ import annotations

import asyncio
import socket
import threading

import pytest

from comms.transport import FleetKeys, Reply
from comms.zenoh_transport import ZenohSettings, ZenohTransport, endpoints
from planning.errors import SightlinkError


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def pair():
    port = free_port()
    server = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    client = ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    await server.open()
    await client.open()
    for _ in range(100):
        if server.connected() and client.connected():
            break
        await asyncio.sleep(0.05)
    return server, client


def test_publish_subscribe_request_reply():
    keys = FleetKeys("t1")

    async def run():
        server, client = await pair()
        loop_thread = threading.get_ident()
        got: list[tuple[str, bytes, bool]] = []
        sub = server.subscribe(keys.state("*"), lambda k, d: got.append((k, d, threading.get_ident() == loop_thread)))

        async def handler(key: str, payload: bytes) -> Reply | None:
            if payload == b"silent":
                return None
            if payload == b"bad":
                return Reply(b"no", ok=False)
            await asyncio.sleep(0.01)  # a handler may await before answering
            return Reply(payload[::-1])

        server.serve(keys.order(3), handler)
        await asyncio.sleep(0.3)  # declarations propagate
        await client.publish(keys.state(3), b"\x01\x02")
        await client.publish(keys.beacon(1), b"not a state")
        answers = await client.request(keys.order(3), b"abc", timeout=2.0)
        errors = await client.request(keys.order(3), b"bad", timeout=2.0)
        silent = await client.request(keys.order(3), b"silent", timeout=2.0)
        nobody = await client.request(keys.order(4), b"abc", timeout=0.5)
        for _ in range(40):
            if got:
                break
            await asyncio.sleep(0.05)
        sub.close()
        await client.close()
        assert not client.connected()
        await server.close()
        return got, answers, errors, silent, nobody

    got, answers, errors, silent, nobody = asyncio.run(run())
    assert got == [("sightlink/@v1/t1/vehicle/3/state", b"\x01\x02", True)]
    assert answers == [Reply(b"cba", True)]
    assert errors == [Reply(b"no", False)]
    assert silent == [] and nobody == []


def test_settings_are_validated():
    with pytest.raises(SightlinkError, match="endpoint"):
        ZenohSettings(listen=("127.0.0.1:7447",))
    with pytest.raises(SightlinkError, match="at least one"):
        ZenohSettings()
    with pytest.raises(SightlinkError, match="cannot listen"):
        ZenohSettings(listen=("tcp/127.0.0.1:1",), mode="client")
    assert endpoints("127.0.0.1:1, udp/127.0.0.1:2") == ("tcp/127.0.0.1:1", "udp/127.0.0.1:2")
    with pytest.raises(SightlinkError, match="fleet name"):
        FleetKeys("a/b")
    # every key lives under the verbatim version chunk
    k = FleetKeys("f")
    assert {k.state(1), k.order(1), k.progress(1), k.beacon(2)} == {
        "sightlink/@v1/f/vehicle/1/state", "sightlink/@v1/f/vehicle/1/order",
        "sightlink/@v1/f/vehicle/1/progress", "sightlink/@v1/f/unit/2/beacon"}


def test_link_loss_is_reported_and_the_session_reconnects():
    async def run():
        port = free_port()
        listen = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",))
        # the connecting side starts first: nothing listens yet, which must not fail
        client = ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
        await client.open()
        seen = [client.connected()]

        async def until(value: bool) -> bool:
            for _ in range(200):
                if client.connected() == value:
                    return True
                await asyncio.sleep(0.05)
            return False

        server = ZenohTransport(listen)
        await server.open()
        seen.append(await until(True))
        await server.close()
        seen.append(await until(False))
        server = ZenohTransport(listen)
        await server.open()
        seen.append(await until(True))
        await server.close()
        await client.close()
        return seen

    assert asyncio.run(run()) == [False, True, True, True]
