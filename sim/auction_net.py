"""A discrete-event network for `comms.auction.AuctionNode`s: repair auctions without sockets.

Each vehicle runs a real `AuctionNode`. The validity rounds that trigger auctions are
modelled, not run: every `round_period_s` each live vehicle decides on the units still
unrepaired, over a network of the live vehicles from which every other one is missing with
probability `loss` (a lost answer shrinks a round's coverage, `comms.protocol`), so
auctioneers disagree exactly when rounds do. Frames take a random latency and each copy is
lost with probability `loss` (a broadcast independently per receiver); with `bitrate` set
they share one radio channel as in `sim.validity_net` (air time as
`comms.xbee_transport.air_time` accounts it, one frame at a time). A bid takes a random
time to compute (the car-like planner); a winner drives for cost / speed and then the unit
counts as repaired. Vehicles can die at given times: from then on they neither send nor
receive nor finish a drive. Used by the auction's tests.
"""

from __future__ import annotations

import heapq
import random
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from comms.auction import AuctionNode, AuctionParams, Move, NeedBid, Outcome, Send
from comms.codec import SIG_SIZE, encode
from comms.protocol import Roster
from comms.xbee_transport import PUBLISH_HEADER, air_time


@dataclass(frozen=True)
class MoveRecord:
    """Vehicle `vehicle` started driving at `time` for `event` (unit `unit`); `arrives` at the goal
    (None: it died on the way, at `ends`)."""

    time: float
    vehicle: int
    event: tuple[int, int]
    unit: int
    arrives: float | None
    ends: float


@dataclass(frozen=True)
class AuctionRun:
    """What the auctions did: every move, every outcome (time, outcome), when each unit was
    repaired, and the network's counts."""

    moves: tuple[MoveRecord, ...]
    outcomes: tuple[tuple[float, Outcome], ...]
    repaired: dict[int, float]
    messages: int
    bytes_sent: int
    lost: int
    air_time_s: float = 0.0

    def movers(self, event: tuple[int, int]) -> set[int]:
        return {m.vehicle for m in self.moves if m.event == event}

    def driving_at(self, unit: int, t: float) -> set[int]:
        """Vehicles driving for `unit` at time `t`."""
        return {m.vehicle for m in self.moves if m.unit == unit and m.time <= t < m.ends}


def run_auctions(roster: Roster, costs: Mapping[tuple[int, int], float | None], missing: Iterable[int],
                 params: AuctionParams | None = None, *, loss: float = 0.0,
                 latency_s: tuple[float, float] = (0.002, 0.020), bid_delay_s: tuple[float, float] = (0.05, 0.4),
                 round_period_s: float = 2.0, deaths: Mapping[int, float] | None = None,
                 horizon_s: float = 60.0, bitrate: float | None = None,
                 rng: random.Random | None = None) -> AuctionRun:
    """Auctions for the `missing` units until all are repaired or `horizon_s` passes.

    `costs[(vehicle, unit)]` is what vehicle would bid for unit (None or absent: cannot help).
    """
    rng = rng or random.Random(0)
    params = params or AuctionParams()
    deaths = dict(deaths or {})
    nodes = {v: AuctionNode(v, roster, params, rng=random.Random(rng.getrandbits(32))) for v in roster.vehicles}
    todo = set(missing)
    events: list[tuple[float, int, str, int, object]] = []
    order = 0
    counts = {"messages": 0, "bytes": 0, "lost": 0, "air": 0.0}
    channel_free = 0.0
    moves: list[MoveRecord] = []
    outcomes: list[tuple[float, Outcome]] = []
    repaired: dict[int, float] = {}
    scheduled: dict[int, float] = {}

    def alive(v: int, t: float) -> bool:
        return t < deaths.get(v, float("inf"))

    def push(t: float, kind: str, v: int, payload: object) -> None:
        nonlocal order
        order += 1
        heapq.heappush(events, (t, order, kind, v, payload))

    def emit(t: float, v: int, outputs) -> None:
        nonlocal channel_free
        for out in outputs:
            if isinstance(out, Send):
                size = len(encode(out.message, v, 0, 0)) + SIG_SIZE
                counts["messages"] += 1
                counts["bytes"] += size
                sent = t
                if bitrate is not None:
                    air = air_time(size + PUBLISH_HEADER.size, bitrate, unicast=out.to is not None)
                    sent = max(t, channel_free) + air
                    channel_free = sent
                    counts["air"] += air
                receivers = [w for w in roster.vehicles if w != v] if out.to is None else [out.to]
                for w in receivers:
                    if rng.random() < loss:
                        counts["lost"] += 1
                        continue
                    push(sent + rng.uniform(*latency_s), "msg", w, (v, out.message))
            elif isinstance(out, NeedBid):
                push(t + rng.uniform(*bid_delay_s), "bid", v, out)
            elif isinstance(out, Move):
                drive = (out.cost or 0.0) / params.speed_mps
                arrives = t + drive if alive(v, t + drive) else None
                moves.append(MoveRecord(t, v, out.event, out.unit, arrives,
                                        t + drive if arrives is not None else deaths[v]))
                if arrives is not None:
                    push(arrives, "arrive", v, out)
            elif isinstance(out, Outcome):
                outcomes.append((t, out))

    def wake(t: float, v: int) -> None:
        w = nodes[v].next_wakeup()
        if w is not None and scheduled.get(v) != max(w, t):
            scheduled[v] = max(w, t)
            push(max(w, t), "tick", v, None)

    for v in roster.vehicles:
        push(rng.uniform(0.0, 0.2), "round", v, None)
    while events:
        t, _, kind, v, payload = heapq.heappop(events)
        if t > horizon_s:
            break
        if kind == "round" and not todo:
            continue
        if not alive(v, t):
            continue
        node = nodes[v]
        if kind == "round":
            live = [w for w in roster.vehicles if alive(w, t)]
            network = [w for w in live if w == v or rng.random() >= loss]
            emit(t, v, node.on_disconnected(sorted(todo), network, t))
            push(t + round_period_s, "round", v, None)
        elif kind == "msg":
            sender, message = payload  # type: ignore[misc]
            emit(t, v, node.handle(sender, message, t))
        elif kind == "bid":
            need: NeedBid = payload  # type: ignore[assignment]
            emit(t, v, node.bid(need.event, costs.get((v, need.unit)), t))
        elif kind == "arrive":
            move: Move = payload  # type: ignore[assignment]
            node.finish(move.event)
            if move.unit in todo:
                todo.discard(move.unit)
                repaired[move.unit] = t
        elif kind == "tick":
            if scheduled.get(v) != t:
                continue
            del scheduled[v]
            emit(t, v, node.tick(t))
        wake(t, v)
    return AuctionRun(tuple(moves), tuple(outcomes), repaired, counts["messages"], counts["bytes"], counts["lost"],
                      counts["air"])
