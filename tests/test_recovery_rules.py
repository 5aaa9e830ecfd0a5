"""Local recovery's rules against the ground station, wired end to end in one process: a real
`rover.recovery.LocalRecovery` (its `AuctionNode`, signing and verification) over an in-process
transport that keeps what it is given. The vehicle's order machine is the test's: it says
whether an order is in progress, and records what recovery asks it to drive."""

from __future__ import annotations

import asyncio
import tomllib

from comms.auth import Signer, Verifier, fleet_key
from comms.messages import AuctionAnswer, AuctionAward, AuctionCall, AwardKind
from comms.transport import Closeable, Transport
from planning.loaders import load_world
from rover.config import config_text, parse_config
from rover.drops import Drops
from rover.network import FleetPicture
from rover.recovery import LocalRecovery

MASTER = bytes(range(32))
FIELD = load_world("field")


class Loop(Transport):
    """Keeps every publication; subscriptions are handed the frames the test delivers."""

    def __init__(self) -> None:
        self.published: list[tuple[str, bytes]] = []
        self.subs: dict[str, object] = {}

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    async def publish(self, key: str, payload: bytes) -> None:
        self.published.append((key, payload))

    def subscribe(self, key, callback) -> Closeable:
        self.subs[key] = callback

        class _Sub(Closeable):
            def close(self) -> None: ...
        return _Sub()

    def serve(self, key, handler) -> Closeable:
        raise NotImplementedError

    async def request(self, key, payload, timeout):
        return []

    def connected(self) -> bool:
        return True


def recovery(busy: list[bool], driven: list) -> tuple[LocalRecovery, Loop]:
    text = config_text(3, "rules", "field", "tcp:127.0.0.1:5760", key_hex=MASTER.hex(), connect=["tcp/127.0.0.1:7447"],
                       tables={"roster": {"vehicles": [1, 2, 3], "units": [10]}})
    config = parse_config(tomllib.loads(text))
    transport = Loop()
    rec = LocalRecovery(config, FIELD, transport, FleetPicture.empty(), lambda: (20.0, 20.0, 0.0),
                        lambda order: driven.append(order), lambda: busy[0], Drops())
    return rec, transport


def test_an_award_does_not_preempt_a_ground_station_order():
    """The rover bid while free; the ground station's order arrives; then the award naming it:
    recovery declines it (the ground station wins) and never hands the order machine a drive."""
    busy, driven = [False], []

    async def run():
        rec, transport = recovery(busy, driven)
        rec.start()
        auctioneer = Signer(fleet_key(MASTER), 1, clock=rec.clock.stamp_ms)
        news = next(k for k in transport.subs if k.endswith("auction_news"))
        now = rec.clock.now()
        call = AuctionCall(1, 7, 10, rec.roster.digest, 5000)
        transport.subs[news](news, auctioneer.seal(call))
        rec.node.bid((1, 7), 4.5, now)  # its bid: it can help (planned while free)
        busy[0] = True                  # the ground station's order is accepted
        transport.subs[news](news, auctioneer.seal(AuctionAward(1, 7, 10, AwardKind.AWARDED, 3, 4.5, 1000)))
        await asyncio.sleep(0.1)
        rec.close()
        return transport.published

    published = asyncio.run(run())
    assert driven == []
    verifier = Verifier(fleet_key(MASTER))
    answers = [m for m in (verifier.decode(p).message for k, p in published if "/auction" in k) if isinstance(m, AuctionAnswer)]
    assert answers == [AuctionAnswer(1, 7, 10, False)]


def test_a_free_rover_takes_the_same_award():
    """The control: a rover with no order in progress accepts the same award."""
    busy, driven = [False], []

    async def run():
        rec, transport = recovery(busy, driven)
        rec.start()
        auctioneer = Signer(fleet_key(MASTER), 1, clock=rec.clock.stamp_ms)
        news = next(k for k in transport.subs if k.endswith("auction_news"))
        transport.subs[news](news, auctioneer.seal(AuctionCall(1, 7, 10, rec.roster.digest, 5000)))
        rec.node.bid((1, 7), 4.5, rec.clock.now())
        transport.subs[news](news, auctioneer.seal(AuctionAward(1, 7, 10, AwardKind.AWARDED, 3, 4.5, 1000)))
        await asyncio.sleep(0.1)
        rec.close()
        return transport.published

    published = asyncio.run(run())
    verifier = Verifier(fleet_key(MASTER))
    answers = [m for m in (verifier.decode(p).message for k, p in published if "/auction" in k) if isinstance(m, AuctionAnswer)]
    assert answers == [AuctionAnswer(1, 7, 10, True)]
