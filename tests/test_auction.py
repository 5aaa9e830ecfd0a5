"""The repair auction (comms.auction): real nodes in a lossy discrete-event network (sim.auction_net)
and the state machine's edge cases by hand."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from comms import codec
from comms.auction import AuctionNode, AuctionParams, Move, NeedBid, Outcome, Send, disconnection
from comms.messages import NO_WINNER, AuctionAnswer, AuctionAward, AuctionBid, AuctionCall, AwardKind
from comms.protocol import Roster
from sim.auction_net import run_auctions
from sim.validity_net import run_round

ROSTER = Roster((1, 2, 3, 4), (10, 11))
#: vehicle 4 cannot help with unit 10; vehicles 2 and 3 tie on it
COSTS = {(1, 10): 30.0, (2, 10): 12.0, (3, 10): 12.0, (4, 10): None,
         (1, 11): 8.0, (2, 11): 5.0, (3, 11): 40.0, (4, 11): 9.0}


def assert_safe(run, per_unit=True):
    """At most one mover per event, one award per rover at a time, and (`per_unit`) one rover
    driving for a unit at any time."""
    for event in {m.event for m in run.moves}:
        assert len(run.movers(event)) == 1, event
    if per_unit:
        assert not unit_overlap(run), run.moves
    for v in ROSTER.vehicles:
        mine = sorted((m.time, m.ends) for m in run.moves if m.vehicle == v)
        for (t0, a0), (t1, _) in zip(mine, mine[1:]):
            assert a0 <= t1, (v, mine)


def unit_overlap(run) -> bool:
    return any(run.driving_at(m.unit, m.time) != {m.vehicle} for m in run.moves)


def test_without_loss_the_lowest_bid_wins_and_ties_go_to_the_lower_id():
    for seed in range(50):
        run = run_auctions(ROSTER, COSTS, [10], rng=random.Random(seed))
        assert [(m.vehicle, m.unit) for m in run.moves] == [(2, 10)], seed
        (_, outcome), = run.outcomes
        assert outcome.kind == "awarded" and outcome.winner == 2 and outcome.event[0] == 1
        assert outcome.bids == {1: 30.0, 2: 12.0, 3: 12.0, 4: None}
        assert run.repaired == {10: pytest.approx(run.moves[0].time + 12.0)}


def test_on_a_shared_radio_channel_the_auction_takes_air_time_and_still_picks_the_lowest():
    fast = run_auctions(ROSTER, COSTS, [10], rng=random.Random(3))
    radio = run_auctions(ROSTER, COSTS, [10], bitrate=9600, rng=random.Random(3))
    assert [m.vehicle for m in radio.moves] == [2]
    assert radio.air_time_s > 0 and fast.air_time_s == 0
    # at 9600 bit/s every frame of an event queues on one channel: the decision comes later
    assert radio.outcomes[0][0] > fast.outcomes[0][0]


def test_two_simultaneous_events_do_not_give_one_rover_two_awards():
    # vehicle 2 is cheapest for both units: it gets one, the other goes to the next bidder
    for seed in range(50):
        run = run_auctions(ROSTER, COSTS, [10, 11], rng=random.Random(seed))
        assert_safe(run)
        assert sorted(m.vehicle for m in run.moves).count(2) == 1, run.moves
        assert set(run.repaired) == {10, 11}
        winners = {o.unit: o.winner for _, o in run.outcomes if o.kind == "awarded"}
        assert winners[10] in (2, 3) and winners[11] in (2, 1)
        assert winners[10] != winners[11]


@pytest.mark.parametrize("loss", [0.1, 0.3, 0.4])
def test_with_loss_never_two_movers_and_units_still_get_repaired(loss):
    """Per event and per rover the guarantee is hard. Per unit across events it rests on the
    election, forwarded awards and the hold-off: none up to 30 % loss here, rare beyond."""
    repaired = total = overlaps = 0
    for seed in range(300):
        run = run_auctions(ROSTER, COSTS, [10, 11], loss=loss, rng=random.Random(seed), horizon_s=120.0)
        assert_safe(run, per_unit=loss <= 0.3)
        overlaps += unit_overlap(run)
        repaired += len(run.repaired)
        total += 2
    assert overlaps <= 3
    assert repaired / total >= 0.95, (repaired, total)


def test_a_bidder_that_dies_after_bidding_does_not_stall_the_fleet():
    # vehicle 2, the best bidder, dies just after its bid: its award goes unanswered
    unanswered = 0
    for seed in range(30):
        run = run_auctions(ROSTER, COSTS, [10], bid_delay_s=(0.05, 0.1), deaths={2: 0.2},
                           rng=random.Random(seed), horizon_s=120.0)
        assert_safe(run)
        assert 10 in run.repaired and run.repaired[10] < 60.0, seed
        first = run.outcomes[0][1]
        if first.winner == 2 and first.kind == "unconfirmed":  # its bid got out, its answer did not
            assert run.movers(first.event) <= {2}  # nobody else moved on that event
            unanswered += 1
    assert unanswered >= 5


def test_an_auctioneer_that_dies_mid_auction_does_not_stall_the_fleet():
    for seed in range(30):
        run = run_auctions(ROSTER, COSTS, [10], deaths={1: 0.25}, rng=random.Random(seed), horizon_s=60.0)
        assert_safe(run)
        assert 10 in run.repaired and run.repaired[10] < 30.0, seed
        assert all(o.event[0] == 2 for _, o in run.outcomes)  # the next-lowest took over


def test_when_nobody_can_help_the_ground_station_is_asked():
    run = run_auctions(ROSTER, {}, [10], rng=random.Random(0), horizon_s=20.0)
    assert run.moves == ()
    kinds = [o.kind for _, o in run.outcomes]
    assert kinds and set(kinds) == {"ground_station"}
    # the hold-off spaces the questions: not one per validity round
    assert len(kinds) <= 20.0 / AuctionParams().hold_off_s + 1


# ---------------------------------------------------------------- the node by hand


def sends(outputs, kind=None):
    return [o for o in outputs if isinstance(o, Send) and (kind is None or isinstance(o.message, kind))]


def test_a_repeated_award_is_answered_again_but_moves_once_and_a_busy_rover_declines():
    node = AuctionNode(3, ROSTER)
    out = node.handle(1, AuctionCall(1, 7, 10, ROSTER.digest, 1000), 0.0)
    need = [o for o in out if isinstance(o, NeedBid)]
    assert need and need[0].event == (1, 7)
    bid = sends(node.bid((1, 7), 4.5, 0.1))
    assert bid[0].to == 1 and bid[0].message == AuctionBid(1, 7, 10, True, 4.5)
    award = AuctionAward(1, 7, 10, AwardKind.AWARDED, 3, 4.5, 1000)
    first = node.handle(1, award, 1.0)
    assert [o for o in first if isinstance(o, Move)] == [Move((1, 7), 10, 4.5)]
    again = node.handle(1, award, 1.2)
    assert not any(isinstance(o, Move) for o in again)
    assert sends(again)[0].message == AuctionAnswer(1, 7, 10, True)
    # holding that award, it bids "cannot help" in another event and declines an award
    out = node.handle(2, AuctionCall(2, 9, 11, ROSTER.digest, 1000), 1.5)
    assert sends(out)[0].message == AuctionBid(2, 9, 11, False)
    out = node.handle(2, AuctionAward(2, 9, 11, AwardKind.AWARDED, 3, 1.0, 1000), 2.0)
    assert not any(isinstance(o, Move) for o in out)
    assert sends(out)[0].message == AuctionAnswer(2, 9, 11, False)
    node.finish((1, 7))
    assert node.holding is None


def test_an_award_for_an_event_it_never_bid_in_is_declined():
    node = AuctionNode(3, ROSTER)
    out = node.handle(1, AuctionAward(1, 5, 10, AwardKind.AWARDED, 3, 1.0, 1000), 0.0)
    assert not any(isinstance(o, Move) for o in out)
    assert sends(out)[0].message.accept is False


def test_a_lower_id_call_for_the_same_unit_cancels_an_auction_still_bidding():
    node = AuctionNode(3, ROSTER)
    key, out = node.start(10, 0.0)
    assert key is not None and sends(out, AuctionCall)
    out = node.handle(1, AuctionCall(1, 4, 10, ROSTER.digest, 1000), 0.1)
    outcome = [o for o in out if isinstance(o, Outcome)]
    assert outcome and outcome[0].kind == "cancelled" and outcome[0].event == key
    assert sends(out, AuctionAward)[0].message.kind == AwardKind.CANCELLED
    assert any(isinstance(o, NeedBid) and o.event == (1, 4) for o in out)
    # the other way round: a higher-id call is ignored while ours bids
    node2 = AuctionNode(1, ROSTER)
    node2.start(10, 0.0)
    assert node2.handle(3, AuctionCall(3, 4, 10, ROSTER.digest, 1000), 0.1) == []


def test_the_auctioneer_closes_early_once_everyone_answered_and_decides_once():
    node = AuctionNode(1, ROSTER, AuctionParams(bid_ms=5000))
    key, _ = node.start(10, 0.0)
    node.bid(key, None, 0.01)
    assert node.handle(2, AuctionBid(1, key[1], 10, True, 7.0), 0.02) == []
    node.handle(3, AuctionBid(1, key[1], 10, True, 6.0), 0.03)
    out = node.handle(4, AuctionBid(1, key[1], 10, False), 0.04)
    award = sends(out, AuctionAward)[0].message
    assert award.winner == 3 and award.kind == AwardKind.AWARDED
    # a late, better bid changes nothing; the winner's refusal passes the award on
    assert node.handle(2, AuctionBid(1, key[1], 10, True, 0.5), 0.05) == []
    out = node.handle(3, AuctionAnswer(1, key[1], 10, False), 0.1)
    assert sends(out, AuctionAward)[0].message.winner == 2
    out = node.handle(2, AuctionAnswer(1, key[1], 10, True), 0.2)
    (outcome,) = [o for o in out if isinstance(o, Outcome)]
    assert outcome.kind == "awarded" and outcome.winner == 2 and outcome.declined == (3,)
    assert node.next_wakeup() is None


def test_an_unanswered_award_ends_unconfirmed_and_nobody_else_is_awarded():
    p = AuctionParams(bid_ms=500, answer_ms=800, retry_ms=200)
    node = AuctionNode(1, ROSTER, p)
    key, _ = node.start(10, 0.0)
    node.handle(2, AuctionBid(1, key[1], 10, True, 3.0), 0.1)
    node.handle(3, AuctionBid(1, key[1], 10, True, 4.0), 0.1)
    now, awards, outcome = 0.1, [], None
    while outcome is None:
        now = node.next_wakeup()
        out = node.tick(now)
        awards += [s.message.winner for s in sends(out, AuctionAward)]
        outcome = next((o for o in out if isinstance(o, Outcome)), None)
    assert set(awards) == {2} and len(awards) >= 3  # repeated, always to the same winner
    assert outcome.kind == "unconfirmed" and outcome.winner == 2
    assert now == pytest.approx(0.5 + 0.8)


def test_foreign_and_malformed_frames_are_counted_and_dropped():
    node = AuctionNode(2, ROSTER)
    other = Roster((1, 2, 3))
    assert node.handle(1, AuctionCall(1, 1, 10, other.digest, 1000), 0.0) == []
    assert node.handle(1, AuctionCall(3, 1, 10, ROSTER.digest, 1000), 0.0) == []
    assert node.handle(99, AuctionCall(99, 1, 10, ROSTER.digest, 1000), 0.0) == []
    assert node.handle(1, AuctionBid(2, 1, 10, True, 1.0), 0.0) == []
    assert node.handle(1, AuctionAward(3, 1, 10, AwardKind.CANCELLED), 0.0) == []
    assert node.drops == {"other roster": 1, "call not from its auctioneer": 1, "sender not a vehicle of the roster": 1,
                          "bid or answer for no event of ours": 1, "award not from its auctioneer": 1}
    with pytest.raises(ValueError):
        node.bid((1, 1), -1.0, 0.0)
    with pytest.raises(ValueError):
        node.bid((1, 1), math.nan, 0.0)


@given(st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1), st.integers(0, 0xFFFF), st.integers(1, 0xFFFE),
       st.floats(0, codec.MAX_COST_M, width=32), st.booleans())
def test_auction_messages_round_trip_through_the_codec(who, event, unit, number, cost, flag):
    kind = AwardKind(number % 3)
    winner = number if kind == AwardKind.AWARDED else NO_WINNER
    for message in (AuctionCall(who, event, unit, number, number),
                    AuctionBid(who, event, unit, flag, cost if flag else 0.0),
                    AuctionAward(who, event, unit, kind, winner, cost, number),
                    AuctionAnswer(who, event, unit, flag)):
        frame = codec.encode(message, 5, 6, 7)
        assert len(frame) + codec.SIG_SIZE <= codec.MAX_FRAME
        assert codec.decode(frame).message == message
        for cut in range(len(frame)):
            assert isinstance(codec.decode(frame[:cut]), codec.Rejection)
        assert isinstance(codec.decode(frame + b"\0"), codec.Rejection)


@pytest.mark.parametrize("kind, fields", [
    ("bid", (1, 2, 3, 1, 3.4e38)), ("bid", (1, 2, 3, 1, -1.0)), ("bid", (1, 2, 3, 1, math.inf)),
    ("award", (1, 2, 3, int(AwardKind.AWARDED), 4, 3.4e38, 100)), ("award", (1, 2, 3, int(AwardKind.AWARDED), 4, -2.0, 100)),
    ("award", (1, 2, 3, int(AwardKind.AWARDED), 4, 5.0, 0)), ("award", (1, 2, 3, int(AwardKind.GROUND_STATION), 4, 0.0, 0)),
    ("call", (1, 2, 3, 0, 0)),
])
def test_absurd_auction_values_are_refused_by_the_decoder(kind, fields):
    # (issue 20) a cost of 3.4e38 switched repair of a unit off everywhere until restart;
    # negative costs and a bidding window of 0 were accepted
    import struct
    layout = {"bid": ("<HIHBf", 11), "award": ("<HIHBHfH", 12), "call": ("<HIHHH", 10)}[kind]
    body = struct.pack(layout[0], *fields)
    frame = codec.HEADER.pack(codec.FORMAT_VERSION, layout[1], 1, 1, (7).to_bytes(6, "little")) + body
    result = codec.decode(frame)
    assert isinstance(result, codec.Rejection) and result.reason == codec.RejectReason.BAD_BYTES


def test_bad_auction_fields_are_rejected_not_raised():
    frame = bytearray(codec.encode(AuctionBid(1, 2, 3, True, 1.0), 1, 1, 1))
    frame[codec.HEADER_SIZE + 8] = 2  # can_help flag
    assert isinstance(codec.decode(bytes(frame)), codec.Rejection)
    frame = bytearray(codec.encode(AuctionAward(1, 2, 3, AwardKind.AWARDED, 4, 1.0, 5), 1, 1, 1))
    frame[codec.HEADER_SIZE + 8] = 7  # kind
    assert isinstance(codec.decode(bytes(frame)), codec.Rejection)
    with pytest.raises(codec.CodecError):
        codec.encode(AuctionBid(1, 2, 3, True, math.inf), 1, 1, 1)


def test_a_validity_round_names_the_units_and_the_network_that_elects_the_auctioneer():
    # vehicles 1-2-3 see each other in a chain, vehicle 4 is out of reach; unit 11 seen by 3 only
    views = {1: ({2}, set()), 2: ({1, 3}, set()), 3: ({2}, {11}), 4: (set(), set())}
    decision = run_round(views, ROSTER, 2, rng=random.Random(0)).decision
    assert not decision.valid
    units, network = disconnection(decision, ROSTER)
    assert units == (10,) and network == (1, 2, 3)
    assert disconnection(decision.report(ROSTER), ROSTER) == (units, network)
    # only the lowest id of the network opens an event
    for v in ROSTER.vehicles:
        out = AuctionNode(v, ROSTER).on_disconnected(units, network, 0.0)
        assert bool(out) == (v == 1)
    other = Roster((1, 2))
    assert disconnection(decision.report(ROSTER), other) == ((), ())


def test_an_auctioneer_that_withdraws_its_event_moves_nobody_and_asks_no_ground_station():
    auctioneer, bidder = AuctionNode(1, ROSTER), AuctionNode(2, ROSTER)
    key, out = auctioneer.start(10, 0.0)
    call = sends(out, AuctionCall)[0].message
    bid_out = bidder.handle(1, call, 0.05)
    need = next(o for o in bid_out if isinstance(o, NeedBid))
    bid = sends(bidder.bid(need.event, 4.0, 0.1))[0].message
    auctioneer.handle(2, bid, 0.15)
    out = auctioneer.withdraw(key, 0.2)
    outcome = [o for o in out if isinstance(o, Outcome)]
    assert outcome and outcome[0].kind == "cancelled" and outcome[0].winner is None
    (cancel,) = sends(out, AuctionAward)
    assert cancel.to is None and cancel.message.kind == AwardKind.CANCELLED
    # the bidder moves on nothing; no award follows, the window's end decides nothing more
    assert not any(isinstance(o, Move) for o in bidder.handle(1, cancel.message, 0.25))
    assert not [o for o in auctioneer.tick(5.0) if isinstance(o, (Send, Outcome))]
    assert auctioneer.withdraw(key, 5.0) == []  # once only
    # the unit is not left quiet: the next round may open a new event at once
    assert auctioneer.start(10, 5.1)[0] is not None


def test_when_the_winners_drive_ends_the_unit_is_auctioned_again_after_the_hold_off_only():
    """A long expected drive keeps the unit quiet until the winner is seen to stop: the
    auctioneer (and any rover that heard the award) may start a new event `hold_off_s` later."""
    params = AuctionParams(speed_mps=1.0, hold_off_s=2.0)
    auctioneer, winner, bystander = (AuctionNode(v, ROSTER, params) for v in (1, 2, 3))
    key, out = auctioneer.start(10, 0.0)
    call = sends(out, AuctionCall)[0].message
    for node in (winner, bystander):
        need = next(o for o in node.handle(1, call, 0.05) if isinstance(o, NeedBid))
        for s in sends(node.bid(need.event, 100.0 if node is winner else None, 0.1)):
            auctioneer.handle(node.me, s.message, 0.15)
    auctioneer.bid(key, None, 0.2)
    award = sends(auctioneer.tick(1.6), AuctionAward)[0].message
    assert award.winner == 2 and award.cost == 100.0
    won = winner.handle(1, award, 1.7)
    assert any(isinstance(o, Move) for o in won)
    auctioneer.handle(2, sends(won, AuctionAnswer)[0].message, 1.75)
    bystander.handle(1, award, 1.7)
    # the expected drive is 100 s: without news of its end, nobody opens an event for the unit
    for node in (auctioneer, bystander):
        assert node.start(10, 50.0)[0] is None
    # the winner stops at 60 s: others see it in its state, it knows it itself
    for node in (auctioneer, bystander):
        node.drive_ended(2, 60.0)
    winner.finish(key, 60.0)
    assert winner.holding is None
    for node in (auctioneer, bystander, winner):
        assert node.start(10, 61.0)[0] is None      # within the hold-off: the rounds catch up
        assert node.start(10, 62.5)[0] is not None  # then at once, not at 100 s + hold-off
    # a drive that ends for another vehicle shortens nothing
    other = AuctionNode(1, ROSTER, params)
    key, _ = other.start(11, 0.0)
    other.bid(key, 80.0, 0.1)
    other.tick(2.0)  # the auctioneer wins its own event: 80 s of expected drive
    other.drive_ended(3, 10.0)
    assert other.start(11, 20.0)[0] is None


def test_an_award_forwarded_after_its_windows_moves_nobody():
    """An auctioneer that still remembers its award answers a later caller with it; the winner
    it named, free again by then, must not take the copy for an award and drive a second time."""
    node = AuctionNode(3, ROSTER)
    need = next(o for o in node.handle(1, AuctionCall(1, 7, 10, ROSTER.digest, 1000), 0.0) if isinstance(o, NeedBid))
    node.bid(need.event, 4.5, 0.1)
    award = AuctionAward(1, 7, 10, AwardKind.AWARDED, 3, 4.5, 1000)
    late = node.handle(1, award, 30.0)  # the windows closed long ago (the answer was lost)
    assert not any(isinstance(o, Move) for o in late) and node.holding is None
    assert sends(late, AuctionAnswer)[0].message.accept is False


def _award_to_2(params):
    """Auctioneer 1, winner 2 (cost 100 m), bystander 3: the award is out and accepted."""
    auctioneer, winner, bystander = (AuctionNode(v, ROSTER, params) for v in (1, 2, 3))
    key, out = auctioneer.start(10, 0.0)
    call = sends(out, AuctionCall)[0].message
    for node in (winner, bystander):
        need = next(o for o in node.handle(1, call, 0.05) if isinstance(o, NeedBid))
        for s in sends(node.bid(need.event, 100.0 if node is winner else None, 0.1)):
            auctioneer.handle(node.me, s.message, 0.15)
    auctioneer.bid(key, None, 0.2)
    award = sends(auctioneer.tick(1.6), AuctionAward)[0].message
    won = winner.handle(1, award, 1.7)
    assert any(isinstance(o, Move) for o in won)
    auctioneer.handle(2, sends(won, AuctionAnswer)[0].message, 1.75)
    bystander.handle(1, award, 1.7)
    return key, auctioneer, winner, bystander


def test_a_winner_lost_mid_drive_frees_its_unit_at_once():
    """A winner that dies while it drives never says its drive ended: once the others notice
    its states stopped (`vehicle_lost`), the unit may be auctioned again at once, where it
    waited for the expected drive (100 s) plus the hold-off."""
    params = AuctionParams(speed_mps=1.0, hold_off_s=5.0)
    key, auctioneer, winner, bystander = _award_to_2(params)
    for node in (auctioneer, bystander):
        assert node.driving() == {10: 2}
        assert node.start(10, 10.0)[0] is None       # the winner drives: nobody opens an event
        node.vehicle_lost(3, 11.0)                   # another vehicle lost: changes nothing
        assert node.start(10, 11.5)[0] is None
        node.vehicle_lost(2, 12.0)
        assert node.driving() == {}
    new_key, out = auctioneer.start(10, 12.1)
    assert new_key is not None and sends(out, AuctionCall)
    # a bystander's call for the unit is not answered with the lost winner's award any more
    call = sends(out, AuctionCall)[0].message
    answer = bystander.handle(1, call, 12.2)
    assert not sends(answer, AuctionAward) and any(isinstance(o, NeedBid) for o in answer)


def test_an_award_never_preempts_an_order_of_another_sender():
    """A rover whose vehicle executes the ground station's order bids "cannot help", declines
    an award that names it (its bid came before the order), and as an auctioneer never awards
    itself; free again, it takes part as before."""
    node = AuctionNode(3, ROSTER)
    need = next(o for o in node.handle(1, AuctionCall(1, 7, 10, ROSTER.digest, 1000), 0.0) if isinstance(o, NeedBid))
    assert sends(node.bid(need.event, 4.5, 0.1))[0].message.can_help
    node.engaged = True  # a ground-station order arrives before the award
    out = node.handle(1, AuctionAward(1, 7, 10, AwardKind.AWARDED, 3, 4.5, 1000), 0.5)
    assert not any(isinstance(o, Move) for o in out)
    assert sends(out)[0].message == AuctionAnswer(1, 7, 10, False)
    need = next(o for o in node.handle(2, AuctionCall(2, 9, 11, ROSTER.digest, 1000), 1.0) if isinstance(o, NeedBid)
                or isinstance(o, Send))
    bids = [need.message] if isinstance(need, Send) else [s.message for s in sends(node.bid(need.event, 2.0, 1.1))]
    assert bids == [AuctionBid(2, 9, 11, False)]
    # as an auctioneer: its own bid is no offer, the award goes to another rover
    auctioneer = AuctionNode(3, ROSTER)
    auctioneer.engaged = True
    key, _ = auctioneer.start(11, 2.0)
    auctioneer.bid(key, 1.0, 2.1)
    auctioneer.handle(4, AuctionBid(3, key[1], 11, True, 9.0), 2.2)
    award = sends(auctioneer.tick(4.0), AuctionAward)
    assert award and award[0].message.winner == 4
    node.engaged = False
    need = next(o for o in node.handle(1, AuctionCall(1, 8, 10, ROSTER.digest, 1000), 5.0) if isinstance(o, NeedBid))
    assert sends(node.bid(need.event, 4.5, 5.1))[0].message.can_help
