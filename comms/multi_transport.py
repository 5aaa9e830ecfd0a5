"""A `Transport` over several transports at once (Zenoh, XBee or both), each message handled once.

Problem: a daemon that speaks over Zenoh and over an XBee radio receives most frames twice,
and must hand each to its callbacks and handlers once; a frame must still get through when
either network alone carries it.

Publish goes out on every open transport, and returns as soon as one has taken the message
(the others catch up in the background, a bounded backlog each). A received payload is delivered once per
subscription: its identity is a 16-byte BLAKE2b digest of (key, payload). For the fleet's
signed frames that is the sender, sequence number and timestamp of the header together with
the tag — and including the tag matters: an identity of (sender, sequence) alone would let a
forged copy that arrives first over the radio shadow the genuine frame arriving over Zenoh.
Requests arriving over several transports run the handler once; every copy of the request
gets the same reply. A request goes out on every transport; replies are merged without
repeats, and once one transport has answered the others get at most `grace` seconds more.

Memory is bounded: at most `remember` identities, each forgotten after `remember_s` seconds
(longer than any path's delay, shorter than the verifier's freshness window). Complexity:
O(payload) per message.
"""

from __future__ import annotations

import asyncio
import collections
import hashlib
import logging
import time
from collections.abc import Sequence

from comms.transport import Callback, Closeable, Handler, Reply, Transport, TransportError

log = logging.getLogger(__name__)


class Deduplicator:
    """Remembers identities for `ttl_s` seconds, at most `capacity` of them (oldest forgotten first)."""

    def __init__(self, capacity: int = 4096, ttl_s: float = 10.0) -> None:
        self.capacity = capacity
        self.ttl_s = ttl_s
        self._seen: collections.OrderedDict[bytes, float] = collections.OrderedDict()
        self.duplicates = 0

    def first(self, identity: bytes, now: float | None = None) -> bool:
        """True the first time `identity` is offered within the window."""
        now = time.monotonic() if now is None else now
        while self._seen and next(iter(self._seen.values())) < now - self.ttl_s:
            self._seen.popitem(last=False)
        if identity in self._seen:
            self.duplicates += 1
            return False
        while len(self._seen) >= self.capacity:
            self._seen.popitem(last=False)
        self._seen[identity] = now
        return True

    def __len__(self) -> int:
        return len(self._seen)


def identity(key: str, payload: bytes) -> bytes:
    digest = hashlib.blake2b(digest_size=16)
    digest.update(key.encode())
    digest.update(b"\0")
    digest.update(payload)
    return digest.digest()


class _Group(Closeable):
    def __init__(self, handles: list[Closeable]) -> None:
        self._handles = handles

    def close(self) -> None:
        for handle in self._handles:
            handle.close()
        self._handles = []


class MultiTransport(Transport):
    """Every transport in `transports` at once; a transport that fails to open is left out
    (logged) unless none opens."""

    def __init__(self, transports: Sequence[Transport], remember: int = 4096, remember_s: float = 10.0,
                 grace: float = 0.1, backlog: int = 32) -> None:
        if not transports:
            raise ValueError("MultiTransport needs at least one transport")
        self.transports = list(transports)
        self._remember, self._remember_s = remember, remember_s
        self.grace = grace
        self._open: list[Transport] = []
        self._answers: collections.OrderedDict[bytes, tuple[float, asyncio.Future]] = collections.OrderedDict()
        #: repeats dropped (subscriptions and requests)
        self.duplicates = 0
        #: messages one transport may still be sending when `publish` returns
        self.backlog = backlog
        #: by transport class: messages not sent on it because it was `backlog` behind
        self.behind: collections.Counter[str] = collections.Counter()
        self._pending: collections.Counter[int] = collections.Counter()
        self._background: set[asyncio.Task] = set()

    async def open(self) -> None:
        results = await asyncio.gather(*(t.open() for t in self.transports), return_exceptions=True)
        self._open = []
        for transport, result in zip(self.transports, results):
            if isinstance(result, BaseException):
                log.error("%s did not open: %s", type(transport).__name__, result)
            else:
                self._open.append(transport)
        if not self._open:
            first = next(r for r in results if isinstance(r, BaseException))
            raise TransportError(f"no transport opened: {first}") from first

    async def close(self) -> None:
        for task in list(self._background):
            task.cancel()
        await asyncio.gather(*self._background, return_exceptions=True)
        await asyncio.gather(*(t.close() for t in self._open), return_exceptions=True)
        self._open = []

    async def publish(self, key: str, payload: bytes) -> None:
        """Out on every open transport; returns once one of them has taken the message. The
        slower ones finish in the background (a radio that waits for its airtime must not hold
        back a frame that Zenoh delivers in a millisecond), at most `backlog` messages behind
        each; beyond that a message is not queued on that transport (counted in `behind`)."""
        loop = asyncio.get_running_loop()
        tasks = []
        for t in self._open:
            if self._pending[id(t)] >= self.backlog:
                self.behind[type(t).__name__] += 1
                continue
            self._pending[id(t)] += 1
            task = loop.create_task(t.publish(key, payload))
            task.add_done_callback(lambda done, k=id(t): self._finished(done, k))
            self._background.add(task)
            tasks.append(task)
        if not tasks:
            raise TransportError(f"publish on {key}: every transport is {self.backlog} messages behind")
        pending, errors = set(tasks), []
        try:
            while pending:
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                for task in done:
                    if task.cancelled():
                        continue
                    error = task.exception()
                    if error is None:
                        return
                    if not isinstance(error, TransportError):
                        raise error
                    errors.append(error)
            raise TransportError(f"publish on {key} failed on every transport: {errors[0] if errors else 'cancelled'}")
        except asyncio.CancelledError:
            for task in pending:
                task.cancel()
            raise

    def _finished(self, task: asyncio.Task, transport: int) -> None:
        """A publish on one transport ended (taken, failed or cancelled): its error logged."""
        self._pending[transport] -= 1
        self._background.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.debug("publish: %s", task.exception())

    def subscribe(self, key: str, callback: Callback) -> Closeable:
        seen = Deduplicator(self._remember, self._remember_s)

        def once(name: str, data: bytes) -> None:
            if seen.first(identity(name, data)):
                callback(name, data)
            else:
                self.duplicates += 1

        return _Group([t.subscribe(key, once) for t in self._open])

    def serve(self, key: str, handler: Handler) -> Closeable:
        async def once(name: str, data: bytes) -> Reply | None:
            ident = identity(name, data)
            now = time.monotonic()
            while self._answers and next(iter(self._answers.values()))[0] < now - self._remember_s:
                self._answers.popitem(last=False)
            known = self._answers.get(ident)
            if known is not None:
                self.duplicates += 1
                return await asyncio.shield(known[1])
            while len(self._answers) >= self._remember:
                self._answers.popitem(last=False)
            future = asyncio.get_running_loop().create_future()
            self._answers[ident] = (now, future)
            try:
                reply = await handler(name, data)
            except BaseException as exc:
                future.set_result(None)
                raise exc
            future.set_result(reply)
            return reply

        return _Group([t.serve(key, once) for t in self._open])

    async def request(self, key: str, payload: bytes, timeout: float) -> list[Reply]:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        tasks = [loop.create_task(t.request(key, payload, timeout)) for t in self._open]
        replies: list[Reply] = []
        seen: set[tuple[bool, bytes]] = set()
        pending = set(tasks)
        try:
            while pending:
                left = deadline - loop.time() + 0.05  # each transport enforces its own timeout
                done, pending = await asyncio.wait(pending, timeout=max(left, 0), return_when=asyncio.FIRST_COMPLETED)
                if not done:
                    break
                for task in done:
                    try:
                        answers = task.result()
                    except TransportError as exc:
                        log.debug("request on %s: %s", key, exc)
                        continue
                    for reply in answers:
                        if (reply.ok, reply.payload) in seen:
                            self.duplicates += 1
                        else:
                            seen.add((reply.ok, reply.payload))
                            replies.append(reply)
                if replies and pending:  # answered: the slower networks get a short grace only
                    deadline = min(deadline, loop.time() + self.grace)
        finally:
            for task in pending:
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
        return replies

    def connected(self) -> bool:
        return any(t.connected() for t in self._open)


def fleet_transport(fleet: str, zenoh=None, xbee=None) -> Transport:
    """The transport a daemon runs: Zenoh (`ZenohSettings`), XBee (`XBeeConfig`) or both at
    once (a MultiTransport); at least one must be given."""
    from comms.xbee_transport import XBeeTransport
    from comms.zenoh_transport import ZenohTransport

    parts: list[Transport] = []
    if zenoh is not None:
        parts.append(ZenohTransport(zenoh))
    if xbee is not None:
        parts.append(XBeeTransport(xbee, fleet))
    if not parts:
        raise TransportError("no transport configured: give zenoh settings, an xbee table, or both")
    return parts[0] if len(parts) == 1 else MultiTransport(parts)


def part(transport: Transport, kind: type) -> Transport | None:
    """The transport of class `kind` in `transport` (itself, or one inside a MultiTransport)."""
    if isinstance(transport, kind):
        return transport
    if isinstance(transport, MultiTransport):
        return next((t for t in transport.transports if isinstance(t, kind)), None)
    return None
