"""Distributed communication-validity check: Algorithm 4 of the dissertation (§3.5.2).

Problem: vehicles A_1..A_n and units B_1..B_m are *in service* (the fleet roster). Each
vehicle knows only what it sees itself, h_i(x): the vehicles and units in its line of sight.
Decide, by messages between the vehicles alone, whether the state is communication-valid:
every unit seen by some vehicle, and the vehicles one connected relay network (the same
question that Algorithm 3, `planning.network.check_network`, answers centrally).

Method. Any vehicle may initiate a round. The round spreads as an echo (a "probe and
echo" wave over the relay graph G_A): a vehicle that is reached for the first time takes
the sender as its parent, merges its own view into α, queries every vehicle it sees except
its parent and the vehicles already asked (Algorithm 4, line 2: "all adjacent vehicles
except the requester"), waits for their answers, merges them (line 4) and reports α to its
parent (line 12). The initiator decides valid iff α holds every member of the roster
(line 6). α is sound whatever is lost: a vehicle enters α only when a reached vehicle sees
it, so it is connected to the initiator, and a unit only when a reached vehicle sees it.
A lost message can only shrink α, never make an invalid state look valid.

Beyond the pseudo-code, which floods without bound on a graph with cycles and waits
forever on a lost message:

- A round is named by (initiator, round id); a vehicle takes part in it once, so the wave
  is finite, and concurrent rounds of different initiators never mix.
- A query carries the set of vehicles already asked (`visited`), so siblings do not ask each
  other, and a hop limit.
- Two vehicles that query each other in the same round (their queries cross) take the
  other's query as its answer: that edge costs two messages and no reply. A query from a
  vehicle the receiver did not ask is answered ENGAGED. With no loss a round therefore
  sends at most two messages per edge of the relay graph (a tree edge: query and report;
  any other edge: two crossing queries, or a query and ENGAGED, or nothing).
- Time: a query carries the receiver's budget; a vehicle answers by its deadline with what
  it has, keeping `margin_ms` per hop for the answer to travel, so answers arrive while the
  asker still waits. Unanswered queries are sent again every `retry_ms` while time remains;
  a repeated query from the parent is answered with the stored report once it is sent.

Messages travel as `comms.messages.ValidityQuery`, `ValidityReply` and `ValidityReport`,
with sets as bitmaps over the roster; this module is a pure state machine (no clock, no
I/O): `ValidityNode.handle`, `initiate` and `tick` take the time and return what to send.

Complexity: O(deg(A_i)) messages and O(n + m) work per message on vehicle A_i; a round
sends O(|E_A|) messages in all and lasts O(depth of the echo tree) hops.
"""

from __future__ import annotations

import hashlib
import random
from collections import Counter, OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field

from comms.codec import MAX_BODY, SIG_SIZE, encode
from comms.messages import ReplyKind, ValidityQuery, ValidityReply, ValidityReport

__all__ = ["Roster", "ProtocolParams", "Send", "Decision", "ValidityNode", "frame_size"]

ProtocolMessage = ValidityQuery | ValidityReply | ValidityReport


def frame_size(message: ProtocolMessage) -> int:
    """Bytes on the air for `message`: header, body and authentication tag."""
    return len(encode(message, 0, 0, 0)) + SIG_SIZE


@dataclass(frozen=True)
class Roster:
    """The vehicles and units in service, in a fixed order that every rover shares.

    Sets travel as bitmaps over this order (vehicles first, then units); `digest` (16 bits of
    SHA-256 over the ids) lets a receiver drop a frame built on another roster.
    """

    vehicles: tuple[int, ...]
    units: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        vehicles, units = tuple(sorted(set(self.vehicles))), tuple(sorted(set(self.units)))
        if len(vehicles) != len(self.vehicles) or len(units) != len(self.units):
            raise ValueError("roster ids must be unique")
        if set(vehicles) & set(units):
            raise ValueError("a roster id cannot be both a vehicle and a unit")
        if not vehicles:
            raise ValueError("a roster needs at least one vehicle")
        if not all(0 <= i <= 0xFFFF for i in vehicles + units):
            raise ValueError("roster ids must be 16-bit")
        object.__setattr__(self, "vehicles", vehicles)
        object.__setattr__(self, "units", units)
        # the largest bitmaps must fit their frames (see comms.codec)
        if (len(vehicles) + 7) // 8 > MAX_BODY - 11 or (len(self.members) + 7) // 8 > MAX_BODY - 19:
            raise ValueError(f"a roster of {len(vehicles)} vehicles and {len(units)} units does not fit "
                             "a radio frame (at most 232 vehicles and 168 members)")
        object.__setattr__(self, "_index", {m: k for k, m in enumerate(self.members)})

    @property
    def members(self) -> tuple[int, ...]:
        return self.vehicles + self.units

    @property
    def digest(self) -> int:
        text = ",".join(map(str, self.vehicles)) + ";" + ",".join(map(str, self.units))
        return int.from_bytes(hashlib.sha256(text.encode()).digest()[:2], "little")

    def bitmap(self, ids: Iterable[int], vehicles_only: bool = False) -> bytes:
        """The bitmap of the roster members among `ids` (others are ignored)."""
        n = len(self.vehicles) if vehicles_only else len(self.members)
        bits = bytearray((n + 7) // 8)
        for i in ids:
            k = self._index.get(i)  # type: ignore[attr-defined]
            if k is not None and k < n:
                bits[k >> 3] |= 1 << (k & 7)
        return bytes(bits)

    def ids(self, bitmap: bytes, vehicles_only: bool = False) -> frozenset[int] | None:
        """The members a bitmap names, or None if it does not have this roster's length."""
        pool = self.vehicles if vehicles_only else self.members
        if len(bitmap) != (len(pool) + 7) // 8 or any(b >> (len(pool) - 8 * k) for k, b in
                                                      enumerate(bitmap) if 8 * (k + 1) > len(pool)):
            return None
        return frozenset(m for k, m in enumerate(pool) if bitmap[k >> 3] >> (k & 7) & 1)


@dataclass(frozen=True)
class ProtocolParams:
    """Timing of a round, in milliseconds (see the module docstring)."""

    budget_ms: int = 3000      # the initiator's whole round
    retry_ms: int = 150        # send an unanswered query again after this
    margin_ms: int = 60        # kept per hop for an answer to travel back
    min_budget_ms: int = 80    # below this a vehicle answers at once with its own view
    hop_limit: int | None = None  # default: the number of vehicles in the roster
    keep_rounds: int = 32      # finished rounds remembered (to answer repeats)

    def __post_init__(self) -> None:
        if not 0 < self.budget_ms <= 0xFFFF:
            raise ValueError("budget_ms must be in 1..65535")
        if self.retry_ms <= 0 or self.margin_ms < 0 or self.min_budget_ms < 0 or self.keep_rounds < 1:
            raise ValueError("retry_ms must be > 0, margin_ms and min_budget_ms >= 0, keep_rounds >= 1")
        if self.hop_limit is not None and not 0 <= self.hop_limit <= 255:
            raise ValueError("hop_limit must be in 0..255")


@dataclass(frozen=True)
class Send:
    """Send `message` to vehicle `to`."""

    to: int
    message: ProtocolMessage


@dataclass(frozen=True)
class Decision:
    """An initiator's answer for its round. `messages` and `bytes_sent` count what the round
    sent as the echo tree reports it: every query, report and awaited ENGAGED answer (with no
    loss, all of the round's traffic); repeats that nobody waits for any more are not in it."""

    initiator: int
    round_id: int
    valid: bool
    covered: frozenset[int]
    missing_vehicles: tuple[int, ...]
    missing_units: tuple[int, ...]
    messages: int
    bytes_sent: int
    duration_s: float
    #: vehicles this initiator asked that had not answered when its budget ran out: what only
    #: they see is missing, and the round cannot tell whether they are cut off or only late
    unanswered: tuple[int, ...] = ()

    def report(self, roster: Roster) -> ValidityReport:
        """The message that publishes this decision."""
        return ValidityReport(self.initiator, self.round_id, roster.digest, self.valid,
                              roster.bitmap(self.missing_vehicles + self.missing_units),
                              min(self.messages, 0xFFFF), self.bytes_sent, round(self.duration_s * 1000))


@dataclass
class _Child:
    sent_at: float
    attempts: int = 1


@dataclass
class _Round:
    initiator: int
    round_id: int
    parent: int | None          # None: this vehicle initiated the round
    started: float
    deadline: float
    hops_left: int
    visited: frozenset[int]
    covered: set[int]
    pending: dict[int, _Child] = field(default_factory=dict)
    asked: frozenset[int] = frozenset()
    queried_by: set[int] = field(default_factory=set)
    messages: int = 0
    bytes_sent: int = 0
    reply: ValidityReply | None = None  # the report once sent (kept to answer repeats)
    decision: Decision | None = None


class ValidityNode:
    """Algorithm 4 on one vehicle, as a state machine.

    Feed it what the vehicle sees (`observe`), the protocol messages that arrive (`handle`)
    and the passing of time (`tick`, at `next_wakeup()` at the latest); each returns the
    `Send`s to make and, on the initiator, the `Decision` of a finished round. Frames that do
    not fit the roster are dropped and counted in `drops` by reason.
    """

    def __init__(self, vehicle_id: int, roster: Roster, params: ProtocolParams | None = None,
                 rng: random.Random | None = None) -> None:
        if vehicle_id not in roster.vehicles:
            raise ValueError(f"vehicle {vehicle_id} is not in the roster")
        self.me = vehicle_id
        self.roster = roster
        self.params = params or ProtocolParams()
        self.hop_limit = len(roster.vehicles) if self.params.hop_limit is None else self.params.hop_limit
        self.seen_vehicles: frozenset[int] = frozenset()
        self.seen_units: frozenset[int] = frozenset()
        self.drops: Counter[str] = Counter()
        self._rounds: OrderedDict[tuple[int, int], _Round] = OrderedDict()
        self._next_round = (rng or random.Random()).getrandbits(32)

    # ------------------------------------------------------------------ inputs
    def observe(self, vehicles: Iterable[int], units: Iterable[int]) -> bool:
        """Set h_i(x), what this vehicle sees now; True if it changed (a reason to initiate)."""
        v = frozenset(vehicles) & frozenset(self.roster.vehicles) - {self.me}
        u = frozenset(units) & frozenset(self.roster.units)
        changed = (v, u) != (self.seen_vehicles, self.seen_units)
        self.seen_vehicles, self.seen_units = v, u
        return changed

    def initiate(self, now: float) -> tuple[int, list[Send | Decision]]:
        """Start a round of this vehicle's own; returns its id and the first sends."""
        round_id = self._next_round
        self._next_round = (self._next_round + 1) & 0xFFFFFFFF
        rnd = self._engage(self.me, round_id, None, now, self.params.budget_ms, self.hop_limit, frozenset())
        return round_id, self._advance(rnd, now)

    def handle(self, sender: int, message: ProtocolMessage, now: float) -> list[Send | Decision]:
        """A protocol message from vehicle `sender` (already authenticated by the transport)."""
        if sender not in self.roster.vehicles or sender == self.me:
            return self._drop("sender not a vehicle of the roster")
        if getattr(message, "roster_digest", None) != self.roster.digest:
            return self._drop("other roster")
        if isinstance(message, ValidityQuery):
            return self._on_query(sender, message, now)
        if isinstance(message, ValidityReply):
            return self._on_reply(sender, message, now)
        return []  # reports are for the fleet's observers, not for the protocol

    def tick(self, now: float) -> list[Send | Decision]:
        """Resend unanswered queries and finish rounds whose deadline has come."""
        out: list[Send | Decision] = []
        for rnd in list(self._rounds.values()):
            if rnd.reply is None and rnd.decision is None:
                out += self._advance(rnd, now)
        return out

    def next_wakeup(self) -> float | None:
        """The latest time at which `tick` must be called next, or None if nothing waits."""
        times = []
        for rnd in self._rounds.values():
            if rnd.reply is None and rnd.decision is None:
                times.append(rnd.deadline)
                last = self._last_ask(rnd)
                times += [t for c in rnd.pending.values() if (t := c.sent_at + self.params.retry_ms / 1000) <= last]
        return min(times, default=None)

    # ------------------------------------------------------------------ the round
    def _engage(self, initiator: int, round_id: int, parent: int | None, now: float, budget_ms: int,
                hops_left: int, visited: frozenset[int]) -> _Round:
        p = self.params
        deadline = now + max(0, budget_ms - p.margin_ms) / 1000 if parent is not None else now + budget_ms / 1000
        rnd = _Round(initiator, round_id, parent, now, deadline, hops_left, visited,
                     covered={self.me} | set(self.seen_vehicles) | set(self.seen_units))
        key = (initiator, round_id)
        self._rounds[key] = rnd
        self._rounds.move_to_end(key)
        while len(self._rounds) > p.keep_rounds:
            self._rounds.popitem(last=False)
        children = self.seen_vehicles - visited - {self.me} - ({parent} if parent is not None else set())
        if hops_left > 0 and now <= self._last_ask(rnd) and children:
            rnd.asked = frozenset(children)
            rnd.visited = visited | {self.me} | children
            rnd.pending = {c: _Child(sent_at=-float("inf"), attempts=0) for c in children}
        return rnd

    def _last_ask(self, rnd: _Round) -> float:
        """The last moment a query can go out: after it the receiver's budget is too small to use."""
        return rnd.deadline - (self.params.margin_ms + self.params.min_budget_ms) / 1000

    def _query_for(self, rnd: _Round, now: float) -> ValidityQuery:
        budget = int((rnd.deadline - now) * 1000 - self.params.margin_ms)
        return ValidityQuery(rnd.initiator, rnd.round_id, self.roster.digest, max(0, min(budget, 0xFFFF)),
                             rnd.hops_left - 1, self.roster.bitmap(rnd.visited, vehicles_only=True))

    def _advance(self, rnd: _Round, now: float) -> list[Send | Decision]:
        """Send the queries that are due, or finish the round if nothing more can come."""
        out: list[Send | Decision] = []
        if rnd.pending and now <= self._last_ask(rnd):
            query = None
            for child_id, child in rnd.pending.items():
                if now >= child.sent_at + self.params.retry_ms / 1000:  # the same sum as next_wakeup's
                    query = query or self._query_for(rnd, now)
                    child.sent_at, child.attempts = now, child.attempts + 1
                    out.append(self._send(rnd, child_id, query))
            return out
        if rnd.pending and now < rnd.deadline:
            return out  # too little time to ask again: wait for answers already on their way
        return out + self._finish(rnd, now)

    def _finish(self, rnd: _Round, now: float) -> list[Send | Decision]:
        unanswered = tuple(sorted(rnd.pending))
        rnd.pending.clear()
        if rnd.parent is None:
            missing = set(self.roster.members) - rnd.covered
            rnd.decision = Decision(
                self.me, rnd.round_id, not missing, frozenset(rnd.covered),
                tuple(sorted(missing & set(self.roster.vehicles))), tuple(sorted(missing & set(self.roster.units))),
                rnd.messages, rnd.bytes_sent, now - rnd.started, unanswered)
            return [rnd.decision]
        reply = ValidityReply(rnd.initiator, rnd.round_id, self.roster.digest, ReplyKind.REPORT,
                              self.roster.bitmap(rnd.covered), 0, 0)
        size = frame_size(reply)
        # the report counts itself: the subtree's messages include this one
        rnd.reply = ValidityReply(reply.initiator, reply.round_id, reply.roster_digest, reply.kind, reply.members,
                                  rnd.messages + 1, rnd.bytes_sent + size)
        return [self._send(rnd, rnd.parent, rnd.reply, counted=False)]

    def _send(self, rnd: _Round, to: int, message: ProtocolMessage, counted: bool = True) -> Send:
        if counted:
            rnd.messages += 1
            rnd.bytes_sent += frame_size(message)
        return Send(to, message)

    # ------------------------------------------------------------------ messages
    def _on_query(self, sender: int, q: ValidityQuery, now: float) -> list[Send | Decision]:
        if q.initiator not in self.roster.vehicles:
            return self._drop("initiator not a vehicle of the roster")
        visited = self.roster.ids(q.visited, vehicles_only=True)
        if visited is None:
            return self._drop("visited bitmap does not fit the roster")
        rnd = self._rounds.get((q.initiator, q.round_id))
        if rnd is None:
            if q.initiator == self.me:
                return self._drop("query for a round of ours that is forgotten")
            rnd = self._engage(q.initiator, q.round_id, sender, now, q.budget_ms, q.hops_left, visited)
            rnd.queried_by.add(sender)
            return self._advance(rnd, now)
        repeat = sender in rnd.queried_by
        rnd.queried_by.add(sender)
        if sender == rnd.parent:
            # the parent asks again: its query or our report was lost
            return [Send(sender, rnd.reply)] if rnd.reply is not None else []
        active = rnd.reply is None and rnd.decision is None
        if sender in rnd.asked and not repeat:
            # crossing queries: the sender takes part through another vehicle, and takes ours as our answer
            rnd.pending.pop(sender, None)
            return self._advance(rnd, now) if active and not rnd.pending else []
        rnd.pending.pop(sender, None)
        engaged = ValidityReply(q.initiator, q.round_id, self.roster.digest, ReplyKind.ENGAGED)
        # the receiver counts an ENGAGED answer: it may still be waiting when our report has gone up
        out: list[Send | Decision] = [Send(sender, engaged)]
        if active and not rnd.pending:
            out += self._advance(rnd, now)
        return out

    def _on_reply(self, sender: int, r: ValidityReply, now: float) -> list[Send | Decision]:
        rnd = self._rounds.get((r.initiator, r.round_id))
        if rnd is None or sender not in rnd.pending or rnd.reply is not None or rnd.decision is not None:
            return []  # late or repeated: nothing waits for it any more
        if r.kind == ReplyKind.REPORT:
            members = self.roster.ids(r.members)
            if members is None:
                return self._drop("members bitmap does not fit the roster")
            rnd.covered |= members
            rnd.messages += r.messages
            rnd.bytes_sent += r.bytes_sent
        else:
            rnd.messages += 1
            rnd.bytes_sent += frame_size(r)
        del rnd.pending[sender]
        return self._advance(rnd, now) if not rnd.pending else []

    def _drop(self, reason: str) -> list[Send | Decision]:
        self.drops[reason] += 1
        return []
