"""The short auction that picks one rover to repair a disconnection, as a pure state machine.

Problem: a validity round (`comms.protocol`) reports unit B_j seen by no vehicle. Every rover
that can help computes a bid (`planning.repair.repair_bid`: the length of its shortest path,
or of a car-like path, into its goal region); exactly one should drive, the cheapest (ties by the lower id), and
nobody at all when none can help, in which case the ground station is asked. Messages may
be lost and rovers may die at any moment.

Choice: a single auctioneer per event decides, and the winner confirms.

- An *event* is named by (auctioneer, event number) and carries the unit. Its auctioneer is
  the lowest-id vehicle of the relay network that the validity round found (the round's
  covered vehicles, `on_disconnected`): with the network connected every round covers the
  same vehicles, so every rover elects the same auctioneer without a message. A dead rover
  drops out of the next round's network, so the next-lowest takes over.
- The auctioneer broadcasts an `AuctionCall` (again every `retry_ms` while bids are
  missing); every rover answers with an `AuctionBid` (a cost, or "cannot help") until the
  window `bid_ms` closes. The award is then decided by one deterministic rule applied once,
  by the auctioneer alone, to the bids it heard: lowest (cost, id). A lost bid only removes
  that bidder; it can never make a second winner, because no other rover decides.
- A rover moves only on an `AuctionAward` that names it, and answers it with an
  `AuctionAnswer`: accept (it then holds this award until its move ends, `finish`) or
  decline (it already holds another award). A rover holds at most one award at a time, so
  two events never send it two ways; a declined award passes to the next bidder. The
  auctioneer repeats an unanswered award until `answer_ms` has passed; if no answer came,
  the outcome is UNCONFIRMED and nobody else is awarded (the winner may be driving with its
  answer lost), so a lost award or answer never makes two movers: at worst nobody moves,
  and a later event repairs the unit.
- Two auctioneers for the same unit (they elected differently, after losses) are resolved by
  the lower id: an auctioneer that hears a lower-id call for its unit while still bidding
  cancels its own auction (broadcasting CANCELLED), a bidder bids only to the lowest-id
  auctioneer it heard for a unit, and declines an award for a unit whose lower-id auction it
  knows of. A rover that knows of an award for the unit still within its drive answers a
  new call for that unit with that award (forwarded: it can cancel an auction, never move
  anyone), and the caller cancels.
- What is hard and what is not: per event at most one rover moves, and a rover holds at most
  one award, whatever is lost. Across two events for one unit (a second auctioneer that
  missed the first award, and every forward of it) this rests on the rules above; in the
  simulator (`sim.auction_net`, four rovers) no overlap happened up to 30 % loss, and 0.2 %
  of runs had one at 40 %. Excluding it outright needs a quorum per unit (a consensus
  round), which costs more messages than the repair itself.
- Only what was called counts: a rover remembers the calls it heard (auctioneer, event,
  unit). An award for an event whose call it never heard from that auctioneer, or for
  another unit, moves nobody, starts no quiet time and is never forwarded (a captured rover
  cannot mute a unit's repair with a made-up award); an award's cost is bounded by the
  codec (`MAX_COST_M`) and, where the world is known, by its size (`comms.auth.Extent`).
- Nobody moves twice for one event: a repeated award is answered again but starts no second
  move. After an award every rover that heard it leaves the unit alone for the winner's
  expected drive (cost / `speed_mps`) plus `hold_off_s`, so the rounds that still see the
  unit missing while the winner drives start no new event. The guess is only a bound: when
  the winner's drive is seen to end (`drive_ended`: its own `finish`, or its state showing
  no order any more), the unit is left alone for `hold_off_s` only, the time the rounds need
  to see the winner's new position. A unit that walked on while the winner drove is then
  auctioned again at once, not after the rest of a guess that may be many times too long.
- Repairs of different units may be driven at once, by different rovers. A goal region is
  exact for the fleet as it stands, and a second rover driving at the same time can take
  away a relay or a sight that the first one's region counts on; the rounds then see what is
  still missing, and a later event repairs it. One repair at a time (as Algorithm 5 moves
  one vehicle at a time) was measured too: the same valid time within the noise of five
  seeds, fewer units back in sight (`benchmarks/bench_mission.py`).
- Deadlines everywhere: a dead bidder is simply not heard; a dead winner leaves an
  UNCONFIRMED outcome at its answer deadline; a dead auctioneer leaves its bidders waiting
  for nothing (they forget the event after its windows), and the next round elects another.
  A winner that dies while it drives is noticed by the others when its states stop
  (`vehicle_lost`, called by the owner): its units are free for a new event at once, not
  after the rest of its expected drive.
- An award never preempts an order in progress: a rover whose vehicle executes an order of
  another sender (the ground station's, say: `engaged`, set by the owner) bids "cannot help"
  and declines an award. The other way round the ground station wins: its order replaces a
  repair drive (the order machine takes the newer order), the drive ends as aborted, and the
  unit's event ends with it (`finish`).
- A split among the vehicles alone (no unit missing, the relay network not connected) is an
  event for `NO_UNIT`: the bids are for rejoining the relay network, and it is auctioned
  like a unit (the owner opens it only when a vehicle outside the network is still alive).
- No rover can help: the outcome is GROUND_STATION, broadcast so every rover knows.

Like `comms.protocol`, the node reads no clock and does no I/O: `start`, `on_disconnected`,
`bid`, `handle`, `tick` take the time and return `Send`s (to one vehicle, or broadcast),
`NeedBid` (compute a bid and call `bid`), `Move` (this rover won: drive the bid's path) and,
on the auctioneer, the `Outcome` to publish.

On a rover (what a daemon wires up): subscribe to `vehicle/<me>/auction` (frames addressed
to this rover: bids and answers to its events, forwarded awards) and `vehicle/*/auction_news`
(calls and awards, broadcast by their auctioneer); send a `Send` with `to` set on
`vehicle/<to>/auction`, one with `to` None on `vehicle/<me>/auction_news`. Feed every own
`Decision` and every invalid `ValidityReport` through `disconnection` into `on_disconnected`;
answer a `NeedBid` with `planning.repair.repair_bid` (in a worker thread; a time-bounded
planner with `stop` at the `NeedBid`'s deadline) and pass its cost to `bid`, keeping the path;
on `Move` drive that path
(checked like any order) and call `finish` when the drive ends; publish every `Outcome`, and
ask the ground station on "ground_station"; call `tick` at `next_wakeup()`.

Complexity: per event, one call (plus repeats) broadcast, one bid per rover, one award (plus
one per decline and repeats) and one answer: O(n) messages; O(n log n) work to rank bids.
"""

from __future__ import annotations

import random
import struct
from collections import Counter, OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field

from comms.messages import (
    NO_UNIT, AuctionAnswer, AuctionAward, AuctionBid, AuctionCall, AuctionMessage, AwardKind, ValidityReport,
)
from comms.protocol import Decision, Roster

__all__ = ["AuctionParams", "EventKey", "Send", "NeedBid", "Move", "Outcome", "AuctionNode", "NO_UNIT",
           "disconnection"]

#: an event's name: (auctioneer id, event number)
EventKey = tuple[int, int]


@dataclass(frozen=True)
class AuctionParams:
    """Timing of an auction (milliseconds unless named otherwise)."""

    bid_ms: int = 1500        # bidding window from the call
    retry_ms: int = 250       # repeat a call while bids are missing, an award while unanswered
    answer_ms: int = 1200     # how long a winner has to answer an award
    speed_mps: float = 1.0    # to turn a winner's cost (metres) into its expected drive time
    hold_off_s: float = 5.0   # extra quiet time for a unit after an award or a failed event
    keep: int = 64            # events remembered

    def __post_init__(self) -> None:
        if not (0 < self.bid_ms <= 0xFFFF and 0 < self.answer_ms <= 0xFFFF and self.retry_ms > 0):
            raise ValueError("bid_ms and answer_ms must be in 1..65535, retry_ms > 0")
        if not (self.speed_mps > 0 and self.hold_off_s >= 0 and self.keep >= 1):
            raise ValueError("speed_mps must be > 0, hold_off_s >= 0, keep >= 1")


@dataclass(frozen=True)
class Send:
    """Send `message` to vehicle `to`, or to every rover when `to` is None."""

    to: int | None
    message: AuctionMessage


@dataclass(frozen=True)
class NeedBid:
    """Compute this rover's bid for `unit` and pass it to `AuctionNode.bid` before `deadline`."""

    event: EventKey
    unit: int
    deadline: float


@dataclass(frozen=True)
class Move:
    """This rover won `event`: drive the path of its bid, then call `AuctionNode.finish`."""

    event: EventKey
    unit: int
    cost: float


@dataclass(frozen=True)
class Outcome:
    """The auctioneer's result for an event, to publish.

    `kind`: "awarded" (the winner accepted), "unconfirmed" (awarded, no answer came: the
    winner may or may not drive; nobody else does), "ground_station" (no rover can help) or
    "cancelled" (a lower-id auctioneer holds the unit). `bids` maps every bidder heard to its
    cost (None: cannot help); `declined` the winners that refused, in order.
    """

    event: EventKey
    unit: int
    kind: str
    winner: int | None
    cost: float | None
    bids: dict[int, float | None]
    declined: tuple[int, ...]
    duration_s: float


Output = Send | NeedBid | Move | Outcome


def disconnection(result: Decision | ValidityReport, roster: Roster) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(units seen by nobody, vehicles of the round's network) from a validity decision or a
    published report; both empty for a valid state or a report on another roster."""
    if result.valid:
        return (), ()
    if isinstance(result, Decision):
        return tuple(result.missing_units), tuple(v for v in roster.vehicles if v in result.covered)
    if result.roster_digest != roster.digest:
        return (), ()
    missing = roster.ids(result.missing)
    if missing is None:
        return (), ()
    units = tuple(u for u in roster.units if u in missing)
    # the initiator's network: every vehicle it did not report missing
    return units, tuple(v for v in roster.vehicles if v not in missing)


def _f32(x: float) -> float:
    """`x` as the wire carries it, so the auctioneer ranks its own bid like everyone else's."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


@dataclass
class _Auction:
    key: EventKey
    unit: int
    started: float
    bid_deadline: float
    bids: dict[int, float | None] = field(default_factory=dict)
    phase: str = "bidding"                 # bidding, awarding, done
    last_call: float = -float("inf")
    ranking: list[tuple[float, int]] = field(default_factory=list)
    winner: int | None = None
    answer_deadline: float = 0.0
    last_award: float = -float("inf")
    declined: list[int] = field(default_factory=list)


@dataclass
class _Entry:
    """An event this rover was called to (as a bidder)."""

    key: EventKey
    unit: int
    forget_at: float
    bid: AuctionBid | None = None
    moved: bool = False
    closed: bool = False


class AuctionNode:
    """One rover's part in repair auctions: auctioneer of its own events, bidder in others'.

    `holding` is the event whose award this rover accepted and is driving for (None: free).
    Frames that do not fit are dropped and counted in `drops` by reason.
    """

    def __init__(self, vehicle_id: int, roster: Roster, params: AuctionParams | None = None,
                 rng: random.Random | None = None) -> None:
        if vehicle_id not in roster.vehicles:
            raise ValueError(f"vehicle {vehicle_id} is not in the roster")
        self.me = vehicle_id
        self.roster = roster
        self.params = params or AuctionParams()
        self.holding: EventKey | None = None
        #: the vehicle executes an order of another sender: no bid, no award accepted (set by the owner)
        self.engaged = False
        self.drops: Counter[str] = Counter()
        self._auctions: OrderedDict[EventKey, _Auction] = OrderedDict()
        self._entries: OrderedDict[EventKey, _Entry] = OrderedDict()
        self._quiet: dict[int, float] = {}    # unit -> time before which no new event starts
        self._driving: dict[int, tuple[float, AuctionAward]] = {}  # unit -> (until, award heard)
        self._called: OrderedDict[EventKey, int] = OrderedDict()  # event -> unit, of every call heard
        self._next_event = (rng or random.Random()).getrandbits(32)

    # ------------------------------------------------------------------ inputs
    def on_disconnected(self, units: Iterable[int], network: Iterable[int], now: float) -> list[Output]:
        """A validity decision: `units` are seen by nobody, `network` the vehicles it covered.

        The lowest-id vehicle of `network` is the auctioneer: if that is this rover, it opens
        an event for every unit that has none running and is not in its quiet time.
        """
        net = set(network) & set(self.roster.vehicles)
        if not net or min(net) != self.me:
            return []
        out: list[Output] = []
        for unit in sorted(set(units)):
            out += self.start(unit, now)[1]
        return out

    def start(self, unit: int, now: float) -> tuple[EventKey | None, list[Output]]:
        """Open an event for `unit` as its auctioneer (None if one runs or the unit is quiet)."""
        driving = self._driving.get(unit)
        if now < self._quiet.get(unit, -float("inf")) or self._busy_unit(unit) or \
                (driving is not None and now < driving[0]):
            return None, []
        key = (self.me, self._next_event)
        self._next_event = (self._next_event + 1) & 0xFFFFFFFF
        auction = _Auction(key, unit, now, now + self.params.bid_ms / 1000)
        self._remember(self._auctions, key, auction)
        return key, [NeedBid(key, unit, auction.bid_deadline)] + self._call(auction, now)

    def bid(self, event: EventKey, cost: float | None, now: float) -> list[Output]:
        """This rover's bid for `event` (None: cannot help), as asked by a `NeedBid`."""
        if cost is not None and not cost >= 0:
            raise ValueError(f"a bid's cost must be a number >= 0, got {cost!r}")
        auction = self._auctions.get(event)
        if auction is not None:
            if auction.phase == "bidding":
                free = self.holding is None and not self.engaged
                auction.bids[self.me] = None if cost is None or not free else _f32(cost)
                return self._advance(auction, now)
            return []
        entry = self._entries.get(event)
        if entry is None or entry.closed or entry.bid is not None:
            return []
        if self.holding is not None or self.engaged:
            cost = None  # it drives for another event, or an order of another sender, already
        entry.bid = AuctionBid(event[0], event[1], entry.unit, cost is not None, 0.0 if cost is None else cost)
        return [Send(event[0], entry.bid)]

    def withdraw(self, event: EventKey, now: float) -> list[Output]:
        """End this auctioneer's own `event` while bidding, without an award: its own picture
        shows the unit in sight after all (the round saw it go before the picture did). The
        event is CANCELLED, so nobody moves and the ground station is not asked."""
        auction = self._auctions.get(event)
        if auction is None or auction.phase != "bidding":
            return []
        cancel = AuctionAward(self.me, event[1], auction.unit, AwardKind.CANCELLED)
        return [Send(None, cancel)] + self._done(auction, now, "cancelled")

    def finish(self, event: EventKey, now: float | None = None) -> None:
        """The move for `event` has ended (arrived, failed or aborted): free for another award.
        With `now`, the unit is left alone for `hold_off_s` from now only (`drive_ended`)."""
        if self.holding == event:
            self.holding = None
        if now is not None:
            self.drive_ended(self.me, now)

    def drive_ended(self, vehicle: int, now: float) -> None:
        """`vehicle`'s drive has ended (it executes no order any more): the units it was awarded
        are left alone for `hold_off_s` from `now`, no longer for the rest of the expected drive."""
        settle = now + self.params.hold_off_s
        for unit, (until, award) in list(self._driving.items()):
            if award.winner == vehicle and until > settle:
                self._driving[unit] = (settle, award)
                self._quiet[unit] = min(self._quiet.get(unit, settle), settle)

    def vehicle_lost(self, vehicle: int, now: float) -> None:
        """`vehicle` is heard no more (its states stopped): if it was driving a repair, its units
        are free for a new event from `now` (no hold-off: nobody is coming)."""
        for unit, (until, award) in list(self._driving.items()):
            if award.winner == vehicle and until > now:
                del self._driving[unit]
                self._quiet[unit] = now

    def driving(self) -> dict[int, int]:
        """{unit: winner} of the awards this rover knows to be driven now."""
        return {unit: award.winner for unit, (_, award) in self._driving.items()}

    def handle(self, sender: int, message: AuctionMessage, now: float) -> list[Output]:
        """An auction message from vehicle `sender` (already authenticated by the transport)."""
        if sender not in self.roster.vehicles or sender == self.me:
            return self._drop("sender not a vehicle of the roster")
        if isinstance(message, AuctionCall):
            if message.auctioneer != sender:
                return self._drop("call not from its auctioneer")
            if message.roster_digest != self.roster.digest:
                return self._drop("other roster")
            return self._on_call(message, now)
        if isinstance(message, AuctionAward):
            if message.auctioneer != sender and message.kind != AwardKind.AWARDED:
                return self._drop("award not from its auctioneer")
            return self._on_award(sender, message, now)
        if isinstance(message, (AuctionBid, AuctionAnswer)):
            auction = self._auctions.get((message.auctioneer, message.event))
            if message.auctioneer != self.me or auction is None or auction.unit != message.unit:
                return self._drop("bid or answer for no event of ours")
            if isinstance(message, AuctionBid):
                return self._on_bid(auction, sender, message, now)
            return self._on_answer(auction, sender, message, now)
        return self._drop("not an auction message")

    def tick(self, now: float) -> list[Output]:
        """Repeat calls and awards that are due, close bidding windows, give up on answers."""
        out: list[Output] = []
        for auction in list(self._auctions.values()):
            if auction.phase != "done":
                out += self._advance(auction, now)
        for entry in self._entries.values():
            if not entry.closed and now >= entry.forget_at:
                entry.closed = True  # its auctioneer went quiet: nothing to wait for
        return out

    def next_wakeup(self) -> float | None:
        """The latest time at which `tick` must be called next, or None if nothing waits."""
        p, times = self.params, []
        for a in self._auctions.values():
            if a.phase == "bidding":
                times += [a.bid_deadline, min(a.bid_deadline, a.last_call + p.retry_ms / 1000)]
            elif a.phase == "awarding":
                times += [a.answer_deadline, min(a.answer_deadline, a.last_award + p.retry_ms / 1000)]
        times += [e.forget_at for e in self._entries.values() if not e.closed]
        return min(times, default=None)

    # ------------------------------------------------------------------ auctioneer
    def _call(self, auction: _Auction, now: float) -> list[Output]:
        auction.last_call = now
        left = max(1, min(0xFFFF, round((auction.bid_deadline - now) * 1000)))
        return [Send(None, AuctionCall(self.me, auction.key[1], auction.unit, self.roster.digest, left))]

    def _advance(self, auction: _Auction, now: float) -> list[Output]:
        p = self.params
        if auction.phase == "bidding":
            everyone = len(auction.bids) == len(self.roster.vehicles)
            if now < auction.bid_deadline and not everyone:
                if now >= auction.last_call + p.retry_ms / 1000:
                    return self._call(auction, now)
                return []
            # the one decision: lowest (cost, id) among the bids heard, minus rovers that
            # this auctioneer already awarded in another live event
            busy = {a.winner for a in self._auctions.values() if a is not auction and a.phase == "awarding"}
            if self.holding is not None or self.engaged:
                busy.add(self.me)
            auction.ranking = sorted((c, v) for v, c in auction.bids.items() if c is not None and v not in busy)
            auction.phase = "awarding"
            return self._award_next(auction, now)
        if auction.phase == "awarding":
            if now >= auction.answer_deadline:
                return self._done(auction, now, "unconfirmed")
            if now >= auction.last_award + p.retry_ms / 1000:
                return self._send_award(auction, now)
        return []

    def _award_next(self, auction: _Auction, now: float) -> list[Output]:
        while auction.ranking:
            cost, winner = auction.ranking.pop(0)
            auction.winner = winner
            if winner == self.me:
                if self.holding is not None or self.engaged:
                    auction.declined.append(winner)
                    continue
                self.holding = auction.key
                # others learn the outcome; the auctioneer needs no answer from itself
                award = AuctionAward(self.me, auction.key[1], auction.unit, AwardKind.AWARDED, self.me, cost)
                self._note_drive(award, now)
                return [Send(None, award), Move(auction.key, auction.unit, cost)] + self._done(auction, now, "awarded")
            auction.answer_deadline = now + self.params.answer_ms / 1000
            return self._send_award(auction, now)
        auction.winner = None
        kind = AwardKind.GROUND_STATION
        return [Send(None, AuctionAward(self.me, auction.key[1], auction.unit, kind))] + \
            self._done(auction, now, "ground_station")

    def _send_award(self, auction: _Auction, now: float) -> list[Output]:
        auction.last_award = now
        cost = auction.bids[auction.winner]
        left = max(1, min(0xFFFF, round((auction.answer_deadline - now) * 1000)))
        award = AuctionAward(self.me, auction.key[1], auction.unit, AwardKind.AWARDED, auction.winner, cost, left)
        self._note_drive(award, now)  # the winner may drive from now on, answered or not
        return [Send(None, award)]

    def _on_bid(self, auction: _Auction, sender: int, bid: AuctionBid, now: float) -> list[Output]:
        if auction.phase != "bidding":
            return []  # late: the decision is made
        auction.bids[sender] = bid.cost if bid.can_help else None
        return self._advance(auction, now)

    def _on_answer(self, auction: _Auction, sender: int, answer: AuctionAnswer, now: float) -> list[Output]:
        if auction.phase != "awarding" or sender != auction.winner:
            return []
        if answer.accept:
            return self._done(auction, now, "awarded")
        auction.declined.append(sender)
        return self._award_next(auction, now)

    def _done(self, auction: _Auction, now: float, kind: str) -> list[Output]:
        auction.phase = "done"
        winner = auction.winner if kind in ("awarded", "unconfirmed") else None
        cost = auction.bids.get(winner) if winner is not None else None
        self._quiet_after(auction.unit, now, cost if kind != "cancelled" else None, kind != "cancelled")
        return [Outcome(auction.key, auction.unit, kind, winner, cost, dict(auction.bids),
                        tuple(auction.declined), now - auction.started)]

    # ------------------------------------------------------------------ bidder
    def _on_call(self, call: AuctionCall, now: float) -> list[Output]:
        key = (call.auctioneer, call.event)
        self._called[key] = call.unit
        self._called.move_to_end(key)
        while len(self._called) > 4 * self.params.keep:
            self._called.popitem(last=False)
        driving = self._driving.get(call.unit)
        if driving is not None and now < driving[0] and (driving[1].auctioneer, driving[1].event) != key:
            return [Send(call.auctioneer, driving[1])]  # the unit is being repaired: tell the caller
        entry = self._entries.get(key)
        if entry is not None:
            return [Send(call.auctioneer, entry.bid)] if entry.bid is not None and not entry.closed else []
        out: list[Output] = []
        for mine in self._auctions.values():
            if mine.unit == call.unit and mine.phase == "bidding":
                if self.me < call.auctioneer:
                    return []  # ours is the auction for this unit: the caller will hear it and yield
                mine.phase = "done"  # a lower id holds the unit: yield before deciding anything
                out.append(Send(None, AuctionAward(self.me, mine.key[1], mine.unit, AwardKind.CANCELLED)))
                out += self._done(mine, now, "cancelled")
        lower = [e for e in self._entries.values() if e.unit == call.unit and not e.closed and e.key[0] < call.auctioneer]
        if lower:
            return out  # bid only to the lowest-id auctioneer heard for a unit
        p = self.params
        forget = now + call.bid_ms / 1000 + 2 * p.answer_ms / 1000
        entry = _Entry(key, call.unit, forget)
        self._remember(self._entries, key, entry)
        if self.holding is not None or self.engaged:
            entry.bid = AuctionBid(call.auctioneer, call.event, call.unit, False)
            return out + [Send(call.auctioneer, entry.bid)]
        return out + [NeedBid(key, call.unit, now + call.bid_ms / 1000)]

    def _on_award(self, sender: int, award: AuctionAward, now: float) -> list[Output]:
        key = (award.auctioneer, award.event)
        if self._called.get(key) != award.unit:
            # an event this rover never heard called (or for another unit): nobody moves for
            # it, it mutes nothing and it is never forwarded; its auctioneer is told no
            self.drops["award for an event never called"] += 1
            if award.kind == AwardKind.AWARDED and award.auctioneer != sender:
                return self._yield(award.unit, key, now)  # a forwarded copy may still cancel ours
            if award.kind == AwardKind.AWARDED and award.winner == self.me:
                return [Send(award.auctioneer, AuctionAnswer(award.auctioneer, award.event, award.unit, False))]
            return []
        out: list[Output] = []
        if award.kind == AwardKind.AWARDED and award.winner != self.me:
            # someone drives for this unit: an auction of ours for it still bidding yields
            self._note_drive(award, now)
            out += self._yield(award.unit, key, now)
        if award.auctioneer != sender:
            return out  # a forwarded award only ever cancels, never moves anyone
        entry = self._entries.get(key)
        if award.kind != AwardKind.AWARDED or award.winner != self.me:
            if entry is not None:
                entry.closed = True
            if award.kind == AwardKind.AWARDED:
                self._quiet_after(award.unit, now, award.cost, True)
            elif award.kind == AwardKind.GROUND_STATION:
                self._quiet_after(award.unit, now, None, True)
            return out
        accept = AuctionAnswer(award.auctioneer, award.event, award.unit, True)
        if self.holding == key or (entry is not None and entry.moved):
            return [Send(award.auctioneer, accept)]  # a repeat: answer again, never move twice
        conflict = any(e.unit == award.unit and e.key[0] < award.auctioneer and e.key != key
                       for e in self._entries.values() if not e.closed or e.moved)
        other = self._driving.get(award.unit)
        conflict |= other is not None and now < other[0] and (other[1].auctioneer, other[1].event) != key
        # past the event's windows an award is a copy that its auctioneer forwarded to a later
        # caller (`_on_call`), never a reason to drive
        if self.holding is not None or self.engaged or entry is None or now >= entry.forget_at or \
                entry.bid is None or not entry.bid.can_help or conflict:
            return [Send(award.auctioneer, AuctionAnswer(award.auctioneer, award.event, award.unit, False))]
        self.holding = key
        entry.moved = entry.closed = True
        self._quiet_after(award.unit, now, award.cost, True)
        self._note_drive(award, now)
        return [Send(award.auctioneer, accept), Move(key, award.unit, award.cost)]

    # ------------------------------------------------------------------ helpers
    def _yield(self, unit: int, other: EventKey, now: float) -> list[Output]:
        """Cancel this rover's auctions for `unit` still bidding: someone drives for it (`other`)."""
        out: list[Output] = []
        for mine in self._auctions.values():
            if mine.unit == unit and mine.phase == "bidding" and mine.key != other:
                mine.phase = "done"
                out.append(Send(None, AuctionAward(self.me, mine.key[1], mine.unit, AwardKind.CANCELLED)))
                out += self._done(mine, now, "cancelled")
        return out

    def _busy_unit(self, unit: int) -> bool:
        """An event for `unit` is open here, as auctioneer or as bidder."""
        return any(a.unit == unit and a.phase != "done" for a in self._auctions.values()) or \
            any(e.unit == unit and not e.closed for e in self._entries.values())

    def _note_drive(self, award: AuctionAward, now: float) -> None:
        """Remember that `award.winner` may drive for `award.unit`, to tell callers of new events."""
        until = now + award.cost / self.params.speed_mps + self.params.hold_off_s
        if until > self._driving.get(award.unit, (-float("inf"), award))[0]:
            self._driving[award.unit] = (until, award)

    def _quiet_after(self, unit: int, now: float, cost: float | None, hold: bool) -> None:
        if not hold:
            return
        drive = (cost or 0.0) / self.params.speed_mps
        self._quiet[unit] = max(self._quiet.get(unit, -float("inf")), now + drive + self.params.hold_off_s)

    def _remember(self, table: OrderedDict, key: EventKey, value) -> None:
        table[key] = value
        while len(table) > self.params.keep:
            old_key, old = table.popitem(last=False)
            if isinstance(old, _Auction) and old.phase != "done":  # never forget a live auction
                table[old_key] = old
                table.move_to_end(old_key, last=False)
                break

    def _drop(self, reason: str) -> list[Output]:
        self.drops[reason] += 1
        return []

