"""The distributed validity protocol (Algorithm 4) against the centralised check (Algorithm 3).

Rounds run in `sim.validity_net`, a discrete-event network of real `ValidityNode`s; the
views come from line of sight on random worlds, and the truth from
`planning.network.check_network`, which shares no code with the protocol.
"""

from __future__ import annotations

import random
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from comms import codec
from comms.messages import ReplyKind, ValidityQuery, ValidityReply, ValidityReport
from comms.protocol import Decision, ProtocolParams, Roster, Send, ValidityNode, frame_size
from planning.network import check_network
from sim.validity_net import run_round, run_rounds
from tests.helpers import free_points, random_world


@lru_cache(maxsize=None)
def random_state(seed: int):
    """A fleet on a random world: (roster, views, valid, relay edges)."""
    rng = np.random.default_rng(seed)
    world = random_world(seed % 60, n_obstacles=int(rng.integers(2, 9)))
    n, m = int(rng.integers(1, 10)), int(rng.integers(0, 10))
    vehicles = free_points(world, n, rng)
    units = free_points(world, m, rng) if m else np.zeros((0, 2))
    check = check_network(world, vehicles, units, sight_range=[None, 40.0, 60.0][seed % 3])
    vids = tuple(range(1, n + 1))
    uids = tuple(range(100, 100 + m))
    views = {vids[i]: ({vids[j] for j in range(n) if check.relay[i, j]},
                       {uids[k] for k in range(m) if check.coverage[i, k]}) for i in range(n)}
    return Roster(vids, uids), views, check.valid, int(check.relay.sum()) // 2


@pytest.mark.slow
def test_agrees_with_the_centralised_check_without_loss():
    valid_states = 0
    for seed in range(1000):
        roster, views, valid, edges = random_state(seed)
        initiator = roster.vehicles[seed % len(roster.vehicles)]
        result = run_round(views, roster, initiator, rng=random.Random(seed))
        assert result.decision is not None and result.decision.valid == valid, seed
        # no loss: at most two messages per relay-graph edge, and the tree counts them all
        assert result.messages <= 2 * edges, (seed, result.messages, edges)
        assert result.decision.messages == result.messages, seed
        assert result.decision.bytes_sent == result.bytes_sent, seed
        if not valid:
            truth = set(roster.members) - _covered_truth(roster, views, initiator)
            assert set(result.decision.missing_vehicles + result.decision.missing_units) == truth, seed
        valid_states += valid
    assert 150 < valid_states < 850  # both answers are well represented


def _covered_truth(roster: Roster, views, initiator: int) -> set[int]:
    """What the initiator's relay component sees: BFS over the views."""
    seen, stack = {initiator}, [initiator]
    while stack:
        v = stack.pop()
        for w in views[v][0]:
            if w not in seen:
                seen.add(w)
                stack.append(w)
    return seen | {x for v in seen for x in views[v][0] | views[v][1]}


@pytest.mark.slow
def test_never_valid_for_an_invalid_state_and_right_under_30_percent_loss():
    right = total = 0
    for seed in range(600):
        roster, views, valid, _ = random_state(seed)
        result = run_round(views, roster, roster.vehicles[-1], loss=0.3, rng=random.Random(seed + 7))
        assert result.decision is not None, seed
        if not valid:
            assert not result.decision.valid, seed
        else:
            total += 1
            right += result.decision.valid
    assert total > 100
    assert right / total >= 0.99, (right, total)


def test_concurrent_initiators_each_get_their_own_answer():
    checked = 0
    for seed in range(200):
        roster, views, valid, _ = random_state(seed)
        if len(roster.vehicles) < 3:
            continue
        starts = [(v, 0.001 * k) for k, v in enumerate(roster.vehicles)]
        results = run_rounds(views, roster, starts, rng=random.Random(seed))
        for vid, _ in starts:
            decision = results[vid].decision
            assert decision is not None and decision.initiator == vid
            # every initiator decides on its own component; the state's validity is the same for all
            assert decision.valid == valid, (seed, vid)
        checked += 1
    assert checked > 100


def test_a_dense_fleet_floods_finitely():
    """Ten vehicles that all see each other: 45 edges, one round, at most 90 messages."""
    roster = Roster(tuple(range(1, 11)), (50, 51))
    views = {v: (set(roster.vehicles) - {v}, {50} if v == 3 else {51} if v == 9 else set()) for v in roster.vehicles}
    result = run_round(views, roster, 1, rng=random.Random(1))
    assert result.decision.valid
    assert result.messages <= 90


def test_a_chain_deeper_than_the_hop_limit_is_cut_short():
    roster = Roster(tuple(range(1, 7)))
    views = {v: ({w for w in (v - 1, v + 1) if 1 <= w <= 6}, set()) for v in roster.vehicles}
    assert run_round(views, roster, 1, rng=random.Random(0)).decision.valid
    short = run_round(views, roster, 1, ProtocolParams(hop_limit=2), rng=random.Random(0)).decision
    assert not short.valid and short.missing_vehicles == (5, 6)


def test_a_lost_vehicle_only_delays_the_answer_to_its_deadline():
    """Vehicle 2 is seen but never answers (its radio is dead), so unit 20, which only vehicle 2
    sees, cannot be known: the round still ends, at its deadline, and says so."""
    roster = Roster((1, 2, 3), (10, 20))
    node = ValidityNode(1, roster, ProtocolParams(budget_ms=1000))
    node.observe([2, 3], [10])
    _, sends = node.initiate(0.0)
    assert {s.to for s in sends} == {2, 3}
    report = ValidityReply(sends[0].message.initiator, sends[0].message.round_id, roster.digest, ReplyKind.REPORT,
                           roster.bitmap([3, 10]), 1, 30)
    assert node.handle(3, report, 0.01) == []
    now, out = 0.01, []
    while not any(isinstance(o, Decision) for o in out):
        now = node.next_wakeup()
        assert now is not None and now <= 1.0 + 1e-9
        out = node.tick(now)
        assert all(s.to == 2 for s in out if isinstance(s, Send))
    decision = next(o for o in out if isinstance(o, Decision))
    assert not decision.valid and decision.missing_units == (20,) and decision.missing_vehicles == ()


def test_frames_of_another_roster_or_from_strangers_are_counted_and_dropped():
    roster = Roster((1, 2), (9,))
    node = ValidityNode(2, roster)
    node.observe([1], [9])
    other = Roster((1, 2, 3))
    q = ValidityQuery(1, 7, other.digest, 1000, 3, other.bitmap([1], vehicles_only=True))
    assert node.handle(1, q, 0.0) == []
    assert node.handle(44, ValidityQuery(1, 7, roster.digest, 1000, 3, b"\x01"), 0.0) == []
    assert node.handle(1, ValidityQuery(1, 7, roster.digest, 1000, 3, b"\x01\x00"), 0.0) == []
    assert node.drops == {"other roster": 1, "sender not a vehicle of the roster": 1,
                          "visited bitmap does not fit the roster": 1}
    # a good query is answered with a report that names what vehicle 2 covers
    out = node.handle(1, ValidityQuery(1, 7, roster.digest, 1000, 3, roster.bitmap([1], vehicles_only=True)), 0.0)
    assert len(out) == 1 and out[0].to == 1 and roster.ids(out[0].message.members) == {1, 2, 9}


@given(st.sets(st.integers(0, 300), min_size=1, max_size=60), st.sets(st.integers(301, 600), max_size=60),
       st.data())
@settings(max_examples=100, deadline=None)
def test_roster_bitmaps_round_trip(vehicles, units, data):
    roster = Roster(tuple(sorted(vehicles)), tuple(sorted(units)))
    chosen = data.draw(st.sets(st.sampled_from(roster.members)))
    assert roster.ids(roster.bitmap(chosen)) == chosen
    chosen_v = {v for v in chosen if v in vehicles}
    assert roster.ids(roster.bitmap(chosen), vehicles_only=False) == chosen
    assert roster.ids(roster.bitmap(chosen_v, vehicles_only=True), vehicles_only=True) == chosen_v
    assert roster.ids(roster.bitmap(chosen) + b"\x00") is None


def test_rosters_that_do_not_fit_a_frame_are_refused():
    with pytest.raises(ValueError, match="does not fit"):
        Roster(tuple(range(100)), tuple(range(1000, 1100)))
    with pytest.raises(ValueError):
        Roster((), (1,))
    with pytest.raises(ValueError):
        Roster((1, 2), (2,))


@given(st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1), st.integers(0, 0xFFFF), st.binary(max_size=21),
       st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1))
def test_protocol_messages_round_trip_through_the_codec(who, round_id, digest, bits, count, size):
    # a query's budget is a window: zero is refused by the decoder (below), so it starts at 1
    for message in (ValidityQuery(who, round_id, digest, max(count, 1), count & 0xFF, bits),
                    ValidityReply(who, round_id, digest, ReplyKind.REPORT, bits, count, size),
                    ValidityReply(who, round_id, digest, ReplyKind.ENGAGED),
                    ValidityReport(who, round_id, digest, bool(count & 1), bits, count, size, size)):
        frame = codec.encode(message, 5, 6, 7)
        assert len(frame) + codec.SIG_SIZE == frame_size(message) <= codec.MAX_FRAME
        assert codec.decode(frame).message == message
    zero_budget = codec.encode(ValidityQuery(who, round_id, digest, 0, count & 0xFF, bits), 5, 6, 7)
    assert isinstance(codec.decode(zero_budget), codec.Rejection)


def test_truncated_protocol_frames_are_rejected_not_raised():
    frame = codec.encode(ValidityReply(1, 2, 3, ReplyKind.REPORT, b"\x07", 1, 2), 1, 1, 1)
    for cut in range(len(frame) - 1):  # a cut bitmap decodes, and the roster refuses its length
        assert isinstance(codec.decode(frame[:cut]), codec.Rejection)
    bad_kind = bytearray(frame)
    bad_kind[codec.HEADER_SIZE + 8] = 9
    assert isinstance(codec.decode(bytes(bad_kind)), codec.Rejection)
