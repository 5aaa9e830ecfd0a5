"""Runs a `comms.protocol.ValidityNode` over any `comms.transport.Transport`.

The protocol's messages are signed frames (`comms.auth`) published on the receiver's key
`vehicle/<to>/validity`; each vehicle subscribes to its own. The transport decides how a
frame travels: over Zenoh a key names its subscriber, over XBee the frame goes unicast to
the module of vehicle <to> (`comms.xbee_transport`). Decisions are published as
`ValidityReport`s on `vehicle/<initiator>/validity_report`, for the fleet and the ground
station; `on_decision` hears this vehicle's own decisions, `on_report` the reports of the
other initiators (local recovery acts on both).

A vehicle initiates a round every `period_s`, and soon after what it sees changes (at most
one round per `min_gap_s`, so a flickering detection does not flood the radio). Everything
runs in the loop that owns the transport; the node itself is pure. Times are the fleet's
(`comms.clock`): in a simulation, simulated seconds.

Rounds overlap (a round may last its whole budget while newer ones finish sooner), so a
verdict is published only if no round that started later has been published already: a
report never goes back in time (the newer verdict stands; the older one is counted in
`superseded`). A "valid" is only as fresh as the views the round gathered, which are as old
as the round: with `valid_within_s`, a valid verdict of a round that lasted longer is not
published (`too_slow`); an invalid one always is (it is never too optimistic). A decision
names the vehicles it asked that never answered (`Decision.unanswered`, logged). Holding such
an invalid verdict back for one more round was tried and withdrawn: with it, rovers followed
the truth within 2 s at only 88-97 % of the instants in the mission test that asks for all.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Iterable

from comms.auth import Signer, Verifier
from comms.clock import FleetClock, WallClock
from comms.codec import Frame
from comms.messages import ValidityQuery, ValidityReply, ValidityReport
from comms.protocol import Decision, Send, ValidityNode
from comms.transport import Closeable, FleetKeys, Transport, TransportError

log = logging.getLogger(__name__)

__all__ = ["ValidityService"]

#: a report signed this much later (ms) than the last one of its initiator counts as newer
#: whatever its round id (an initiator that restarted numbers its rounds anew)
RESTART_MS = 10_000


def _newer(round_id: int, than: int) -> bool:
    """Round ids count up modulo 2**32 on each initiator: is `round_id` after `than`?"""
    return 0 < (round_id - than) & 0xFFFFFFFF < 1 << 31


class ValidityService:
    """One vehicle's part in the distributed validity check.

    `latest` is the newest decision of this vehicle's own rounds, `reports` the newest
    report heard from each initiator, `drops` the frames dropped by reason (the verifier's
    counter), `unsent` the frames a link that was down lost.
    """

    def __init__(self, node: ValidityNode, transport: Transport, keys: FleetKeys, signer: Signer,
                 verifier: Verifier, *, period_s: float = 2.0, min_gap_s: float = 0.5,
                 on_decision: Callable[[Decision], None] | None = None,
                 on_report: Callable[[ValidityReport], None] | None = None,
                 clock: FleetClock | None = None, valid_within_s: float | None = None) -> None:
        if period_s <= 0 or min_gap_s < 0:
            raise ValueError("period_s must be > 0 and min_gap_s >= 0")
        self.node, self.transport, self.keys = node, transport, keys
        self.signer, self.verifier = signer, verifier
        self.period_s, self.min_gap_s = period_s, min_gap_s
        self.on_decision = on_decision
        self.on_report = on_report
        self.fleet_clock = clock or WallClock()
        self.clock = self.fleet_clock.now
        self.latest: Decision | None = None
        self.reports: dict[int, ValidityReport] = {}
        self.drops = verifier.drops
        self.unsent = 0
        self._report_stamps: dict[int, int] = {}
        self.sent = 0
        self.superseded = 0
        #: a "valid" from a round that lasted longer than this is not published (its views are
        #: as old as the round): None, any round's
        self.valid_within_s = valid_within_s
        self.too_slow = 0
        self._subs: list[Closeable] = []
        self._wake = asyncio.Event()
        self._want_round = True
        self._last_round = -float("inf")
        self._published_start = -float("inf")  # start of the newest round whose verdict went out

    # ---------------------------------------------------------------- wiring
    def start(self) -> None:
        """Subscribe to this vehicle's protocol key and to every initiator's reports."""
        v = self.verifier
        self._subs.append(v.subscribe(self.transport, self.keys.validity(self.node.me), self._on_frame,
                                      (ValidityQuery, ValidityReply)))
        self._subs.append(v.subscribe(self.transport, self.keys.validity_report(), self._on_report, ValidityReport))

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs.clear()

    def observe(self, vehicles: Iterable[int], units: Iterable[int]) -> None:
        """What this vehicle sees now; a change asks for a round soon."""
        if self.node.observe(vehicles, units):
            self._want_round = True
            self._wake.set()

    async def run(self) -> None:
        """Initiate rounds and drive the node's timers until cancelled."""
        self.start()
        try:
            while True:
                now = self.clock()
                if now - self._last_round >= self.period_s or (self._want_round and now - self._last_round >= self.min_gap_s):
                    self._want_round = False
                    self._last_round = now
                    _, outputs = self.node.initiate(now)
                    await self._emit(outputs)
                await self._emit(self.node.tick(self.clock()))
                wakeups = [self._last_round + (self.min_gap_s if self._want_round else self.period_s)]
                if (t := self.node.next_wakeup()) is not None:
                    wakeups.append(t)
                self._wake.clear()
                await self.fleet_clock.wait(self._wake, min(wakeups) - self.clock())
        finally:
            self.close()

    # ---------------------------------------------------------------- frames
    def _on_frame(self, frame: Frame, key: str) -> None:
        outputs = self.node.handle(frame.sender, frame.message, self.clock())
        if outputs:
            asyncio.ensure_future(self._emit(outputs))
        self._wake.set()  # the node's next wake-up may have moved

    def _on_report(self, frame: Frame, key: str) -> None:
        # the verifier has checked that only an initiator speaks for its round
        before = self.reports.get(frame.sender)
        stamp = self._report_stamps.get(frame.sender, 0)
        # an older round's report (or a copy) arriving late: the newer one stands; a report
        # signed much later is a restarted initiator's (its round ids start anew)
        if before is not None and not _newer(frame.message.round_id, before.round_id) and \
                frame.timestamp_ms - stamp < RESTART_MS:
            return
        self.reports[frame.sender] = frame.message
        self._report_stamps[frame.sender] = frame.timestamp_ms
        if self.on_report is not None and frame.sender != self.node.me:
            self.on_report(frame.message)

    async def _emit(self, outputs: list[Send | Decision]) -> None:
        for out in outputs:
            try:
                if isinstance(out, Decision):
                    started = self.clock() - out.duration_s
                    if started < self._published_start:
                        self.superseded += 1  # a newer round's verdict is out already
                        log.debug("validity round %08x superseded by a newer one", out.round_id)
                        continue
                    if out.valid and self.valid_within_s is not None and out.duration_s > self.valid_within_s:
                        self.too_slow += 1  # what it saw at the start may be gone: say nothing
                        log.debug("validity round %08x: valid, but %.0f ms old", out.round_id, out.duration_s * 1000)
                        continue
                    if not out.valid and out.unanswered:
                        log.debug("validity round %08x: vehicles %s did not answer", out.round_id,
                                  list(out.unanswered))
                    self._published_start = started
                    self.latest = out
                    log.info("validity round %08x: %s (missing vehicles %s, units %s; %d messages, %.0f ms)",
                             out.round_id, "valid" if out.valid else "INVALID", list(out.missing_vehicles),
                             list(out.missing_units), out.messages, out.duration_s * 1000)
                    if self.on_decision is not None:
                        self.on_decision(out)
                    await self.transport.publish(self.keys.validity_report(self.node.me),
                                                 self.signer.seal(out.report(self.node.roster)))
                else:
                    self.sent += 1
                    await self.transport.publish(self.keys.validity(out.to), self.signer.seal(out.message))
            except TransportError as exc:  # a link that is down loses the frame; the protocol retries
                self.unsent += 1
                log.debug("protocol frame not sent: %s", exc)
