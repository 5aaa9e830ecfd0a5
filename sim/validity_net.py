"""A discrete-event network for `comms.protocol.ValidityNode`s: rounds without sockets.

Each vehicle runs a real `ValidityNode`; messages take a random latency, are lost with a
given probability, and with `bitrate` set they share one radio channel: a frame occupies the
air as `comms.xbee_transport.air_time` accounts it (radio overheads, the 3-byte air header, the
MAC acknowledgement of a unicast), one frame at a time as on a single DigiMesh channel, so a
round's duration includes its air time. Used by the protocol's tests (against
Algorithm 3 on random states) and by its benchmark.
"""

from __future__ import annotations

import heapq
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from comms.protocol import Decision, ProtocolParams, Roster, Send, ValidityNode, frame_size
from comms.xbee_transport import PUBLISH_HEADER, air_time


@dataclass(frozen=True)
class RoundResult:
    """What one round did: the initiator's decision (None if none came) and the network's counts."""

    decision: Decision | None
    messages: int
    bytes_sent: int
    lost: int
    duration_s: float
    air_time_s: float


def run_round(views: Mapping[int, tuple[set[int], set[int]]], roster: Roster, initiator: int,
              params: ProtocolParams | None = None, **kwargs) -> RoundResult:
    """One round of `initiator` over vehicles whose views are `views[id] = (vehicles, units)`."""
    return run_rounds(views, roster, [(initiator, 0.0)], params, **kwargs)[initiator]


def run_rounds(views: Mapping[int, tuple[set[int], set[int]]], roster: Roster,
               initiators: Sequence[tuple[int, float]], params: ProtocolParams | None = None, *,
               loss: float = 0.0, latency_s: tuple[float, float] = (0.002, 0.010),
               bitrate: float | None = None, rng: random.Random | None = None,
               horizon_s: float = 120.0) -> dict[int, RoundResult]:
    """Rounds started by `initiators` = [(vehicle, start time s), ...], all in one network.

    A vehicle sends only to vehicles it sees (the radio follows line of sight, as the relay
    graph does); the simulator asserts it. Network counts are shared by concurrent rounds.
    """
    rng = rng or random.Random(0)
    nodes = {}
    for vid in roster.vehicles:
        node = ValidityNode(vid, roster, params, rng=random.Random(rng.getrandbits(32)))
        seen_v, seen_u = views.get(vid, (set(), set()))
        node.observe(seen_v, seen_u)
        nodes[vid] = node
    events: list[tuple[float, int, str, int, int, object]] = []  # (time, order, kind, to, sender, message)
    order = 0
    channel_free = 0.0
    counts = {"messages": 0, "bytes": 0, "lost": 0, "air": 0.0}
    decisions: dict[int, Decision] = {}

    def emit(now: float, sender: int, outputs) -> None:
        nonlocal order, channel_free
        for out in outputs:
            if isinstance(out, Decision):
                decisions.setdefault(out.initiator, out)
                continue
            assert isinstance(out, Send)
            assert out.to in nodes[sender].seen_vehicles, "the protocol sent to a vehicle it does not see"
            size = frame_size(out.message)
            counts["messages"] += 1
            counts["bytes"] += size
            start = now
            if bitrate is not None:
                air = air_time(size + PUBLISH_HEADER.size, bitrate, unicast=True)
                start = max(now, channel_free)
                channel_free = start + air
                counts["air"] += air
                start += air
            if rng.random() < loss:
                counts["lost"] += 1
                continue
            order += 1
            heapq.heappush(events, (start + rng.uniform(*latency_s), order, "msg", out.to, sender, out.message))

    scheduled: dict[int, float] = {}  # one pending tick per vehicle; older ones are stale

    def wake(now: float, vids) -> None:
        nonlocal order
        for vid in vids:
            t = nodes[vid].next_wakeup()
            if t is not None and scheduled.get(vid) != max(t, now):
                scheduled[vid] = max(t, now)
                order += 1
                heapq.heappush(events, (max(t, now), order, "tick", vid, vid, None))

    for vid, t0 in initiators:
        order += 1
        heapq.heappush(events, (t0, order, "start", vid, vid, None))
    now = 0.0
    while events and len(decisions) < len(initiators):
        now, _, kind, to, sender, message = heapq.heappop(events)
        if now > horizon_s:
            break
        if kind == "start":
            emit(now, to, nodes[to].initiate(now)[1])
        elif kind == "msg":
            emit(now, to, nodes[to].handle(sender, message, now))  # type: ignore[arg-type]
        elif scheduled.get(to) == now:
            del scheduled[to]
            emit(now, to, nodes[to].tick(now))
        else:
            continue
        wake(now, [to])
    return {vid: RoundResult(decisions.get(vid), counts["messages"], counts["bytes"], counts["lost"],
                             decisions[vid].duration_s if vid in decisions else now - t0, counts["air"])
            for vid, t0 in initiators}
