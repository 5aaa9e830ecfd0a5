"""The fleet's clock (`comms.clock`) and what reads it: simulated UTC shared by every member,
frame freshness in its seconds, and validity reports that never go back in time."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given
from hypothesis import strategies as st

from comms.auth import Signer, Verifier, generate_key
from comms.clock import MAX_SPEEDUP, ScaledClock, WallClock, clock_from_table
from comms.codec import Rejection
from comms.messages import Mode, ReplyKind, ValidityReply, VehicleState
from comms.protocol import Decision, ProtocolParams, Roster, Send, ValidityNode
from comms.transport import Closeable, FleetKeys, Transport
from comms.validity import ValidityService
from planning.errors import SightlinkError


class Ticker:
    """A monotonic and a UNIX clock that the test moves by hand (wall seconds)."""

    def __init__(self, unix: float) -> None:
        self.mono, self.unix0, self.mono0 = 100.0, unix, 100.0

    def monotonic(self) -> float:
        return self.mono

    def unix(self) -> float:
        return self.unix0 + (self.mono - self.mono0)


@given(st.floats(0.1, MAX_SPEEDUP), st.floats(0.0, 50.0), st.floats(0.0, 500.0), st.floats(0.0, 200.0))
def test_members_started_apart_agree_on_the_simulated_time(speedup, started_apart, elapsed, origin_back):
    """Two members of one simulation read the same fleet time whenever each was started: it is
    origin + speedup x (wall - origin), as a sped-up autopilot's GPS time is."""
    wall = Ticker(1.7e9)
    origin = wall.unix() - origin_back
    first = ScaledClock(speedup, origin, monotonic=wall.monotonic, unix=wall.unix)
    wall.mono += started_apart
    second = ScaledClock(speedup, origin, monotonic=wall.monotonic, unix=wall.unix)
    wall.mono += elapsed
    expected = origin + speedup * (wall.unix() - origin)
    assert first.now() == pytest.approx(expected, abs=1e-3)
    assert second.now() == pytest.approx(expected, abs=1e-3)
    assert abs(first.stamp_ms() - second.stamp_ms()) <= 1
    # one wall second is `speedup` fleet seconds, both ways
    before = first.now()
    wall.mono += 1.0
    assert first.now() - before == pytest.approx(speedup, abs=1e-4)
    assert first.wall(speedup) == pytest.approx(1.0)


def test_a_stamp_ages_in_simulated_seconds_and_a_wall_clock_is_the_default():
    wall = Ticker(1.7e9)
    clock = ScaledClock(10.0, wall.unix(), monotonic=wall.monotonic, unix=wall.unix)
    stamp = clock.stamp_ms()
    wall.mono += 0.5  # half a wall second: five simulated ones
    assert clock.age_s(stamp) == pytest.approx(5.0, abs=1e-3)
    assert isinstance(clock_from_table(None), WallClock)
    assert isinstance(clock_from_table({"speedup": 1}), WallClock)
    assert isinstance(clock_from_table({"speedup": 4, "origin_unix": 1.7e9}), ScaledClock)
    assert WallClock().rate == 1.0 and WallClock().wall(2.0) == 2.0


@pytest.mark.parametrize("table, field", [
    ({"speedup": 4}, "clock.origin_unix"), ({"speedup": 0, "origin_unix": 1.0}, "clock.speedup"),
    ({"speedup": 1000, "origin_unix": 1.0}, "clock.speedup"), ({"speedup": True, "origin_unix": 1.0}, "clock.speedup"),
    ({"speedup": 2, "origin_unix": float("nan")}, "clock.origin_unix"), ({"rate": 2}, "clock.rate"),
    (5, "clock"), ("4x", "clock"),
])
def test_a_bad_clock_table_is_one_clear_error(table, field):
    with pytest.raises(SightlinkError, match=field):
        clock_from_table(table)


def test_frames_are_fresh_by_the_fleets_clock_not_the_wall():
    """At 10x a frame stamped 20 simulated seconds ago (2 wall seconds) is stale for a window of
    10 s; the same frame read by a wall clock would be from the future."""
    wall = Ticker(1.7e9)
    key = generate_key()
    sim = ScaledClock(10.0, wall.unix() - 100.0, monotonic=wall.monotonic, unix=wall.unix)
    frame = Signer(key, 3, clock=sim.stamp_ms).seal(VehicleState(3, 0.0, 0.0, 0.0, Mode.HOLD))
    assert not isinstance(Verifier(key, window_ms=10_000, clock=sim.stamp_ms).decode(frame), Rejection)
    wall.mono += 2.0
    late = Verifier(key, window_ms=10_000, clock=sim.stamp_ms).decode(frame)
    assert isinstance(late, Rejection)


class Recorder(Transport):
    """An in-process transport that keeps what is published (no network: the test is about order)."""

    def __init__(self) -> None:
        self.published: list[tuple[str, bytes]] = []

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    async def publish(self, key: str, payload: bytes) -> None:
        self.published.append((key, payload))

    def subscribe(self, key, callback) -> Closeable:
        raise NotImplementedError

    def serve(self, key, handler) -> Closeable:
        raise NotImplementedError

    async def request(self, key, payload, timeout):
        return []

    def connected(self) -> bool:
        return True


def decision(round_id: int, valid: bool, duration_s: float) -> Decision:
    return Decision(1, round_id, valid, frozenset({1, 2}), (), () if valid else (10,), 2, 40, duration_s)


def test_a_rounds_verdict_is_never_published_after_a_newer_ones():
    """Rounds overlap: a round that started first but took 2.8 s finishes after a newer round
    of 0.1 s. Its "valid" is older than the newer "invalid" and is not published."""
    key = generate_key()
    roster = Roster((1, 2), (10,))
    wall = Ticker(1.7e9)
    clock = ScaledClock(1.0, wall.unix(), monotonic=wall.monotonic, unix=wall.unix)
    transport = Recorder()
    service = ValidityService(ValidityNode(1, roster), transport, FleetKeys("f"), Signer(key, 1), Verifier(key),
                              clock=clock)
    heard = []
    service.on_decision = heard.append
    wall.mono += 3.0
    asyncio.run(service._emit([decision(2, False, 0.1)]))    # started 0.1 s ago
    asyncio.run(service._emit([decision(1, True, 2.8)]))     # started 2.8 s ago: older
    wall.mono += 1.0
    asyncio.run(service._emit([decision(3, True, 0.2)]))     # newer again: published
    assert [(d.round_id, d.valid) for d in heard] == [(2, False), (3, True)]
    assert service.superseded == 1 and service.latest.round_id == 3
    reports = [Verifier(key).decode(p).message for k, p in transport.published]
    assert [(r.round_id, r.valid) for r in reports] == [(2, False), (3, True)]


def test_a_valid_from_a_round_slower_than_its_freshness_bound_is_not_published():
    """The views a round gathers are as old as the round: with `valid_within_s` a "valid" of a
    slower round is held back, an "invalid" never is."""
    key = generate_key()
    wall = Ticker(1.7e9)
    clock = ScaledClock(1.0, wall.unix(), monotonic=wall.monotonic, unix=wall.unix)
    transport = Recorder()
    service = ValidityService(ValidityNode(1, Roster((1, 2), (10,))), transport, FleetKeys("f"), Signer(key, 1),
                              Verifier(key), clock=clock, valid_within_s=0.6)
    wall.mono += 5.0
    asyncio.run(service._emit([decision(1, True, 0.9)]))
    wall.mono += 1.0
    asyncio.run(service._emit([decision(2, False, 0.9)]))
    wall.mono += 1.0
    asyncio.run(service._emit([decision(3, True, 0.3)]))
    reports = [Verifier(key).decode(p).message for k, p in transport.published]
    assert [(r.round_id, r.valid) for r in reports] == [(2, False), (3, True)]
    assert service.too_slow == 1


def test_a_loop_waiting_on_an_event_stops_when_cancelled_as_the_event_is_set():
    """The race that kept rover daemons from stopping: the event is set and the task cancelled in
    the same turn of the loop. `asyncio.wait_for(event.wait(), ...)` on Python 3.11 loses the
    cancellation there (the loop below then runs on for ever); `wait_event` must not."""
    from comms.clock import wait_event

    async def trial() -> bool:
        event = asyncio.Event()

        async def loop() -> None:
            while True:
                await wait_event(event, 10.0)
                event.clear()

        task = asyncio.create_task(loop())
        await asyncio.sleep(0)
        event.set()
        task.cancel()
        done, _ = await asyncio.wait({task}, timeout=2.0)
        return bool(done) and task.cancelled()

    async def main() -> list[bool]:
        return [await trial() for _ in range(20)]

    assert all(asyncio.run(main()))
    # and it still answers as a wait does: set before, set during, never set
    async def answers() -> tuple[bool, bool, bool]:
        e = asyncio.Event()
        e.set()
        later = asyncio.Event()
        asyncio.get_running_loop().call_later(0.05, later.set)
        return await wait_event(e, 0.0), await wait_event(later, 5.0), await wait_event(asyncio.Event(), 0.05)

    assert asyncio.run(answers()) == (True, True, False)


def test_a_decision_names_the_vehicles_that_never_answered():
    """Vehicle 1 sees 2 and 3, unit 10 is behind 3 (only 3 sees it), and 3 never answers: the
    round is invalid for want of unit 10, and says that 3 did not answer."""
    node = ValidityNode(1, Roster((1, 2, 3), (10,)), ProtocolParams(budget_ms=500, retry_ms=100))
    node.observe([2, 3], [])
    _, sent = node.initiate(0.0)
    assert sorted(s.to for s in sent if isinstance(s, Send)) == [2, 3]
    reply = ValidityReply(1, sent[0].message.round_id, node.roster.digest, ReplyKind.REPORT,
                          node.roster.bitmap({2}), 1, 40)
    node.handle(2, reply, 0.1)
    t, out = 0.1, []
    while not any(isinstance(o, Decision) for o in out) and t < 2.0:
        t += 0.05
        out = node.tick(t)
    (d,) = [o for o in out if isinstance(o, Decision)]
    assert not d.valid and d.unanswered == (3,) and d.missing_units == (10,)
