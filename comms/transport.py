"""The transport interface every sightlink daemon talks through, and the fleet's key space.

A `Transport` moves opaque byte strings (signed frames from `comms.auth`) under string keys:
publish/subscribe for streams (vehicle states, unit beacons, order progress) and
request/reply with a timeout for orders. Callbacks and handlers run in the asyncio loop that
opened the transport, never in a transport thread, so daemons need no locks.

Keys (`FleetKeys`), for fleet `<fleet>`:

    sightlink/@v1/<fleet>/vehicle/<id>/state     VehicleState, published by the vehicle
    sightlink/@v1/<fleet>/vehicle/<id>/order     queried with OrderPart frames; the reply is an
                                                 OrderAck or OrderRefusal frame, or an error
                                                 reply naming why the frame was dropped
    sightlink/@v1/<fleet>/vehicle/<id>/progress  OrderProgress, published by the vehicle
    sightlink/@v1/<fleet>/unit/<id>/beacon       UnitBeacon, published by the unit
    sightlink/@v1/<fleet>/vehicle/<id>/validity  validity protocol frames *to* vehicle <id>
                                                 (`comms.validity`), published by its peers
    sightlink/@v1/<fleet>/vehicle/<id>/validity_report
                                                 ValidityReport of the rounds <id> initiated
    sightlink/@v1/<fleet>/vehicle/<id>/auction_news
                                                 auction calls and awards of auctioneer <id>
                                                 (`comms.auction`), broadcast
    sightlink/@v1/<fleet>/gs/<id>/status         queried (a nonce) at ground-station service
                                                 <id>; the reply is its fleet picture as
                                                 authenticated JSON (`comms.station`)
    sightlink/@v1/<fleet>/gs/<id>/decisions      every decision of service <id>, authenticated
                                                 JSON (`comms.station`)

Signing (`comms.auth`): every member signs what it publishes with its own Ed25519 key, and
a receiver accepts a frame only for what the signer's role may say on it (a vehicle's own
state, replies and progress; a unit's own beacon; a ground station's order parts).

`@v1` is a Zenoh verbatim chunk: wildcards never match it, so a subscriber to
`sightlink/**` does not receive another format version by accident. Ids are decimal.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import re
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from comms.clock import wait_event
from planning.errors import SightlinkError

_FLEET = re.compile(r"[A-Za-z0-9_-]{1,32}")


@dataclass(frozen=True)
class FleetKeys:
    """Key expressions of one fleet."""

    fleet: str

    def __post_init__(self) -> None:
        if not _FLEET.fullmatch(self.fleet):
            raise SightlinkError(f"fleet name must be 1-32 letters, digits, '-' or '_', got {self.fleet!r}")

    @property
    def prefix(self) -> str:
        return f"sightlink/@v1/{self.fleet}"

    def state(self, vehicle: int | str = "*") -> str:
        return f"{self.prefix}/vehicle/{vehicle}/state"

    def order(self, vehicle: int | str) -> str:
        return f"{self.prefix}/vehicle/{vehicle}/order"

    def progress(self, vehicle: int | str = "*") -> str:
        return f"{self.prefix}/vehicle/{vehicle}/progress"

    def beacon(self, unit: int | str = "*") -> str:
        return f"{self.prefix}/unit/{unit}/beacon"

    def validity(self, vehicle: int | str) -> str:
        return f"{self.prefix}/vehicle/{vehicle}/validity"

    def validity_report(self, vehicle: int | str = "*") -> str:
        return f"{self.prefix}/vehicle/{vehicle}/validity_report"

    def auction_news(self, vehicle: int | str = "*") -> str:
        return f"{self.prefix}/vehicle/{vehicle}/auction_news"

    def auction(self, vehicle: int | str) -> str:
        """Auction frames addressed to `vehicle` (bids, answers, forwarded awards)."""
        return f"{self.prefix}/vehicle/{vehicle}/auction"

    def relay(self, vehicle: int | str = "*") -> str:
        """Frames that `vehicle` heard and passes on, unchanged, over a line-of-sight radio that
        reaches only its neighbours: units' beacons (`rover.network`) and auction frames
        (`rover.recovery`)."""
        return f"{self.prefix}/vehicle/{vehicle}/relay"

    def repair(self, vehicle: int | str = "*") -> str:
        """`vehicle`'s repair decisions as authenticated JSON (`comms.station`; too large for a radio frame)."""
        return f"{self.prefix}/vehicle/{vehicle}/repair"

    def gs_status(self, station: int | str) -> str:
        return f"{self.prefix}/gs/{station}/status"

    def gs_decisions(self, station: int | str = "*") -> str:
        return f"{self.prefix}/gs/{station}/decisions"


@dataclass(frozen=True)
class Reply:
    """One answer to a request. `ok` False carries a short reason (a dropped frame)."""

    payload: bytes
    ok: bool = True


class Closeable(abc.ABC):
    @abc.abstractmethod
    def close(self) -> None: ...


#: subscriber callback: (key, payload)
Callback = Callable[[str, bytes], None]
#: request handler: (key, payload) -> reply, or None to send no reply at all
Handler = Callable[[str, bytes], Awaitable[Reply | None]]


class TransportError(RuntimeError):
    """The transport could not be opened or has failed."""


class Transport(abc.ABC):
    """Publish/subscribe and request/reply over some network. Use as an async context manager."""

    @abc.abstractmethod
    async def open(self) -> None: ...

    @abc.abstractmethod
    async def close(self) -> None: ...

    @abc.abstractmethod
    async def publish(self, key: str, payload: bytes) -> None: ...

    @abc.abstractmethod
    def subscribe(self, key: str, callback: Callback) -> Closeable:
        """Call `callback(key, payload)` in the loop for every sample matching `key` (wildcards allowed)."""

    @abc.abstractmethod
    def serve(self, key: str, handler: Handler) -> Closeable:
        """Answer requests on `key` with `await handler(key, payload)`."""

    @abc.abstractmethod
    async def request(self, key: str, payload: bytes, timeout: float) -> list[Reply]:
        """Every reply received within `timeout` seconds (empty if nobody answered)."""

    @abc.abstractmethod
    def connected(self) -> bool:
        """True while at least one other node is reachable."""

    async def __aenter__(self) -> "Transport":
        await self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


async def open_until(transport: Transport, stop: asyncio.Event, log: logging.Logger,
                     first_s: float = 0.5, most_s: float = 10.0) -> bool:
    """Open `transport`, trying again after `first_s`, doubling up to `most_s` wall seconds, until
    it opens (True) or `stop` is set (False). A daemon starts before its network does (Zenoh's
    router, the radio's serial device): it waits for it, saying so in `log`."""
    delay = first_s
    while not stop.is_set():
        try:
            await transport.open()
            return True
        except TransportError as exc:
            log.warning("%s; retrying in %.1f s", exc, delay)
            await wait_event(stop, delay)
            delay = min(delay * 2, most_s)
    return False
