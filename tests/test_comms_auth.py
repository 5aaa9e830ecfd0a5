"""comms.auth: tags checked against hashlib directly, forgery, replay, staleness, fuzz."""

from __future__ import annotations

import hashlib
import hmac
import os

import pytest
from hypothesis import assume, given, settings, strategies as st

from comms import codec
from comms.auth import Signer, Verifier, load_key, parse_key
from comms.codec import TAG_SIZE, Frame, RejectReason, Rejection
from comms.messages import OrderAck, OrderPart, UnitBeacon, VehicleState
from planning.errors import SightlinkError

KEY = bytes(range(32))
T0 = 1_750_000_000_000


class Clock:
    def __init__(self, t: int = T0) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def beacon(i: int = 1) -> UnitBeacon:
    return UnitBeacon(i, 10.0, 20.0, 1)


def test_tag_is_truncated_hmac_sha256_of_the_frame():
    data = Signer(KEY, 5, clock=Clock()).seal(beacon())
    body, mac = data[:-TAG_SIZE], data[-TAG_SIZE:]
    assert TAG_SIZE == 12
    assert mac == hmac.new(KEY, body, hashlib.sha256).digest()[:12]
    assert codec.decode(body).message == beacon()


def test_round_trip_and_counts():
    clock = Clock()
    signer, verifier = Signer(KEY, 5, clock=clock), Verifier(KEY, clock=clock)
    frames = [verifier.decode(signer.seal(beacon(i))) for i in range(3)]
    assert [f.message for f in frames] == [beacon(i) for i in range(3)]
    assert [f.seq for f in frames] == [1, 2, 3] and {f.sender for f in frames} == {5}
    assert verifier.accepted == 3 and verifier.rejected == 0


def test_wrong_key_is_a_bad_tag():
    clock = Clock()
    data = Signer(os.urandom(32), 5, clock=clock).seal(beacon())
    result = Verifier(KEY, clock=clock).decode(data)
    assert isinstance(result, Rejection) and result.reason == RejectReason.BAD_TAG


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_any_bit_flip_is_rejected(data):
    clock = Clock()
    frame = bytearray(Signer(KEY, 5, clock=clock).seal(OrderPart(1, 2, T0 + 5000, 0, 1, ((1.0, 2.0),))))
    bit = data.draw(st.integers(0, 8 * len(frame) - 1))
    frame[bit // 8] ^= 1 << (bit % 8)
    result = Verifier(KEY, clock=clock).decode(bytes(frame))
    assert isinstance(result, Rejection)
    assert result.reason in (RejectReason.BAD_TAG, RejectReason.WRONG_VERSION)


def test_replay_is_rejected_and_reordering_is_not():
    clock = Clock()
    signer, verifier = Signer(KEY, 5, clock=clock), Verifier(KEY, clock=clock)
    a = signer.seal(beacon(1))
    clock.t += 10
    b = signer.seal(beacon(2))
    assert isinstance(verifier.decode(b), Frame)
    assert isinstance(verifier.decode(a), Frame)  # late but fresh, never seen: fine
    for again in (a, b):
        result = verifier.decode(again)
        assert isinstance(result, Rejection) and result.reason == RejectReason.REPLAY
    assert verifier.counts[RejectReason.REPLAY] == 2


def test_stale_and_future_frames_are_rejected():
    clock = Clock()
    verifier = Verifier(KEY, window_ms=30_000, clock=clock)
    signer = Signer(KEY, 5, clock=clock)
    old = signer.seal(beacon(), timestamp_ms=T0 - 30_001)
    future = signer.seal(beacon(), timestamp_ms=T0 + 30_001)
    edge = signer.seal(beacon(), timestamp_ms=T0 - 30_000)
    assert verifier.decode(old).reason == RejectReason.STALE
    assert verifier.decode(future).reason == RejectReason.STALE
    assert isinstance(verifier.decode(edge), Frame)


def test_a_replay_after_the_window_is_stale():
    clock = Clock()
    signer, verifier = Signer(KEY, 5, clock=clock), Verifier(KEY, window_ms=1000, clock=clock)
    data = signer.seal(beacon())
    assert isinstance(verifier.decode(data), Frame)
    clock.t += 1001
    assert verifier.decode(data).reason == RejectReason.STALE


def test_a_restarted_sender_is_accepted():
    clock = Clock()
    verifier = Verifier(KEY, clock=clock)
    assert isinstance(verifier.decode(Signer(KEY, 5, clock=clock).seal(beacon())), Frame)
    clock.t += 1
    # a new process: its sequence starts over, its timestamps do not
    assert isinstance(verifier.decode(Signer(KEY, 5, clock=clock).seal(beacon())), Frame)


def test_senders_are_independent():
    clock = Clock()
    verifier = Verifier(KEY, clock=clock)
    assert isinstance(verifier.decode(Signer(KEY, 5, clock=clock).seal(beacon())), Frame)
    assert isinstance(verifier.decode(Signer(KEY, 6, clock=clock).seal(beacon())), Frame)


def test_bounded_memory_never_reopens_a_replay():
    clock = Clock()
    signer, verifier = Signer(KEY, 5, clock=clock), Verifier(KEY, max_remembered=4, clock=clock)
    sent = []
    for i in range(20):
        clock.t += 1
        sent.append(signer.seal(beacon(i)))
        assert isinstance(verifier.decode(sent[-1]), Frame)
    assert len(verifier._seen[5]) <= 4
    for data in sent:
        assert verifier.decode(data).reason == RejectReason.REPLAY


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=100))
def test_decode_never_raises_and_counts_every_drop(data):
    verifier = Verifier(KEY)
    result = verifier.decode(data)
    assert isinstance(result, (Frame, Rejection))
    assert verifier.rejected + verifier.accepted == 1


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 64))
def test_truncated_frames_are_rejected(n):
    clock = Clock()
    data = Signer(KEY, 5, clock=clock).seal(VehicleState(5, 1.0, 2.0, 3.0, seen_units=(1, 2)))
    assume(n < len(data))
    result = Verifier(KEY, clock=clock).decode(data[:n])
    assert isinstance(result, Rejection)
    assert result.reason in (RejectReason.TRUNCATED, RejectReason.BAD_TAG)


def test_keys(tmp_path):
    with pytest.raises(SightlinkError, match="at least 16 bytes"):
        Signer(b"short", 1)
    with pytest.raises(SightlinkError, match="hexadecimal"):
        parse_key("not hex")
    assert parse_key(" 00112233445566778899aabbccddeeff\n") == bytes.fromhex("00112233445566778899aabbccddeeff")
    path = tmp_path / "fleet.key"
    path.write_text(KEY.hex() + "\n")
    path.chmod(0o600)
    assert load_key(path) == KEY
    with pytest.raises(SightlinkError, match="no such file"):
        load_key(tmp_path / "missing.key")
    # (#9 keys) a key others may read is refused, not warned about
    for mode in (0o644, 0o640, 0o606):
        path.chmod(mode)
        with pytest.raises(SightlinkError, match="lets group or others"):
            load_key(path)
    os.mkfifo(tmp_path / "fifo.key")
    with pytest.raises(SightlinkError, match="not a regular file"):
        load_key(tmp_path / "fifo.key")


def test_hkdf_matches_rfc5869_and_binds_roles():
    from comms.auth import fleet_key, hkdf, order_key
    # RFC 5869, test case 1
    ikm = bytes.fromhex("0b" * 22)
    okm = hkdf(ikm, bytes.fromhex("f0f1f2f3f4f5f6f7f8f9"), 42, salt=bytes.fromhex("000102030405060708090a0b0c"))
    assert okm.hex() == ("3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf"
                         "34007208d5b887185865")
    keys = {fleet_key(KEY), *(order_key(KEY, v) for v in range(1, 50))}
    assert len(keys) == 50  # every role and vehicle its own key
    # a frame sealed with vehicle 3's order key does not verify as vehicle 4's
    frame = Signer(order_key(KEY, 3), 0xFF00).seal(OrderAck(1, 3, 1, 1, True))
    assert isinstance(Verifier(order_key(KEY, 4)).decode(frame), Rejection)
    assert not isinstance(Verifier(order_key(KEY, 3)).decode(frame), Rejection)


def test_replay_memory_survives_a_restart_and_a_clock_step_back(tmp_path):
    # (#4) the same recorded frame: after a restart of the receiver, and after its clock
    # stepped back 21 s, it is still a replay (or stale), never accepted again
    from comms.auth import ReplayStore
    t = [1_700_000_000_000]
    frame = Signer(KEY, 9, clock=lambda: t[0]).seal(OrderAck(1, 2, 1, 1, True))
    first = Verifier(KEY, clock=lambda: t[0], store=ReplayStore(tmp_path / "replay.json"))
    assert not isinstance(first.decode(frame), Rejection)
    t[0] += 25_000
    restarted = Verifier(KEY, clock=lambda: t[0], store=ReplayStore(tmp_path / "replay.json"))
    assert restarted.decode(frame).reason == RejectReason.REPLAY
    t[0] += 20_000  # now 45 s after the frame: stale
    assert restarted.decode(frame).reason == RejectReason.STALE
    t[0] -= 21_000  # the clock steps back: the frame is inside the window again
    again = Verifier(KEY, clock=lambda: t[0], store=ReplayStore(tmp_path / "replay.json"))
    assert again.decode(frame).reason in (RejectReason.REPLAY, RejectReason.STALE)
    # without a store (the old behaviour) the restarted receiver takes it
    assert not isinstance(Verifier(KEY, clock=lambda: t[0]).decode(frame), Rejection)
