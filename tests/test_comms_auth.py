"""comms.auth: Ed25519 signatures checked with the library directly, roles, rosters, forgery,
replay, staleness, the future-stamped flood, fuzz."""

from __future__ import annotations

import json
import os

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import assume, given, settings, strategies as st

from comms import codec
from comms.auth import (
    Credentials, Extent, Member, MemberRoster, ReplayStore, Role, Signer, Verifier, bench_private_key,
    load_key, load_roster, parse_key, public_bytes,
)
from comms.codec import SIG_SIZE, Frame, RejectReason, Rejection
from comms.drops import Drops
from comms.messages import (
    AuctionAward, AuctionCall, AwardKind, OrderAck, OrderPart, UnitBeacon, ValidityReport, VehicleState,
)
from planning.errors import SightlinkError

KEY = bytes(range(32))
T0 = 1_750_000_000_000


class Clock:
    def __init__(self, t: int = T0) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def beacon(i: int = 5) -> UnitBeacon:
    return UnitBeacon(i, 10.0, 20.0, 1)


def test_signature_is_ed25519_of_the_frame_by_the_senders_own_key():
    clock = Clock()
    data = Signer(KEY, 5, clock=clock).seal(beacon())
    body, signature = data[:-SIG_SIZE], data[-SIG_SIZE:]
    assert SIG_SIZE == 64 and len(data) <= codec.MAX_FRAME
    # checked with the library directly, against the public key derived for member 5 only
    bench_private_key(codec_secret(), 5).public_key().verify(signature, body)
    with pytest.raises(Exception):
        bench_private_key(codec_secret(), 6).public_key().verify(signature, body)
    assert codec.decode(body).message == beacon()


def codec_secret() -> bytes:
    return KEY  # a Signer given bytes derives the member's key from them (bench mode)


def test_round_trip_and_counts():
    clock = Clock()
    signer, verifier = Signer(KEY, 5, clock=clock), Verifier(KEY, clock=clock)
    frames = [verifier.decode(signer.seal(beacon())) for i in range(3)]
    assert [f.message for f in frames] == [beacon()] * 3
    assert [f.seq for f in frames] == [1, 2, 3] and {f.sender for f in frames} == {5}
    assert verifier.accepted == 3 and verifier.rejected == 0


def test_wrong_key_is_a_bad_signature():
    clock = Clock()
    data = Signer(os.urandom(32), 5, clock=clock).seal(beacon())
    result = Verifier(KEY, clock=clock).decode(data)
    assert isinstance(result, Rejection) and result.reason == RejectReason.BAD_SIGNATURE


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_any_bit_flip_is_rejected(data):
    clock = Clock()
    frame = bytearray(Signer(KEY, 0xFF00, clock=clock).seal(OrderPart(1, 2, T0 + 5000, 0, 1, ((1.0, 2.0),))))
    bit = data.draw(st.integers(0, 8 * len(frame) - 1))
    frame[bit // 8] ^= 1 << (bit % 8)
    result = Verifier(KEY, clock=clock).decode(bytes(frame))
    assert isinstance(result, Rejection)


# ---------------------------------------------------------------- rosters and roles

@pytest.fixture
def fleet():
    """A real roster: two rovers, a unit, a ground station, each with its own key."""
    keys = {i: Ed25519PrivateKey.generate() for i in (1, 2, 101, 0xFF00)}
    roles = {1: Role.ROVER, 2: Role.ROVER, 101: Role.UNIT, 0xFF00: Role.GROUND_STATION}
    authority = Ed25519PrivateKey.generate()
    roster = MemberRoster("demo", 1, [Member(i, roles[i], public_bytes(k)) for i, k in keys.items()])
    return keys, roster, authority


def test_each_member_may_say_only_its_own(fleet):
    keys, roster, _ = fleet
    clock = Clock()
    verifier = Verifier(roster, clock=clock)
    signers = {i: Signer(k, i, clock=clock) for i, k in keys.items()}

    def sent(member, message):
        return verifier.decode(signers[member].seal(message))

    assert isinstance(sent(101, UnitBeacon(101, 1.0, 2.0)), Frame)
    assert isinstance(sent(1, VehicleState(1, 1.0, 2.0)), Frame)
    assert isinstance(sent(0xFF00, OrderPart(1, 2, T0 + 5000, 0, 1, ((1.0, 2.0),))), Frame)
    assert isinstance(sent(1, AuctionCall(1, 7, 101, 0, 1500)), Frame)
    refused = [
        sent(101, UnitBeacon(102, 1.0, 2.0)),       # a unit speaking for another unit
        sent(1, UnitBeacon(101, 1.0, 2.0)),         # a rover speaking for a unit
        sent(101, VehicleState(101, 1.0, 2.0)),     # a unit posing as a vehicle
        sent(2, VehicleState(1, 1.0, 2.0)),         # a rover speaking for another rover
        sent(1, OrderPart(1, 2, T0 + 5000, 0, 1, ((1.0, 2.0),))),  # a rover issuing an order
        sent(2, AuctionCall(1, 7, 101, 0, 1500)),   # a call for another's auction
        sent(2, AuctionAward(1, 7, 101, AwardKind.GROUND_STATION)),  # an award of another's auction
        sent(2, ValidityReport(1, 3, 0, False, b"", 0, 0, 0)),  # a report of another's round
    ]
    assert [r.reason for r in refused] == [RejectReason.NOT_PERMITTED] * len(refused)
    # signing as another member with one's own key fails the signature
    forged = Signer(keys[1], 2, clock=clock).seal(VehicleState(2, 1.0, 2.0))
    assert verifier.decode(forged).reason == RejectReason.BAD_SIGNATURE
    assert verifier.drops.totals["not permitted"] == len(refused)


def test_roster_file_is_checked_under_the_authority_and_never_goes_back(fleet, tmp_path):
    keys, roster, authority = fleet
    path = tmp_path / "roster.json"
    path.write_bytes(roster.signed(authority))
    loaded = load_roster(path, authority.public_key(), "demo")
    assert loaded.members == roster.members
    with pytest.raises(SightlinkError, match="does not verify"):
        load_roster(path, Ed25519PrivateKey.generate().public_key())
    doc = json.loads(path.read_text())
    doc["members"][0]["role"] = "ground_station"  # a rover promoting itself
    path.write_text(json.dumps(doc))
    with pytest.raises(SightlinkError, match="does not verify"):
        load_roster(path, authority.public_key())
    with pytest.raises(SightlinkError, match="not 'other'"):
        path.write_bytes(roster.signed(authority))
        load_roster(path, authority.public_key(), "other")
    # revocation: version 2 without rover 2; afterwards version 1 is refused
    floor = tmp_path / "roster_version"
    newer = MemberRoster("demo", 2, [m for i, m in roster.members.items() if i != 2])
    path.write_bytes(newer.signed(authority))
    load_roster(path, authority.public_key(), floor_file=floor)
    path.write_bytes(roster.signed(authority))
    with pytest.raises(SightlinkError, match="older than version 2"):
        load_roster(path, authority.public_key(), floor_file=floor)
    clock = Clock()
    revoked = Signer(keys[2], 2, clock=clock).seal(VehicleState(2, 1.0, 2.0))
    assert Verifier(newer, clock=clock).decode(revoked).reason == RejectReason.NOT_PERMITTED


def test_a_reloaded_roster_is_adopted_only_when_newer_and_signed_by_the_authority(fleet, tmp_path):
    from comms.auth import RosterFile
    keys, roster, authority = fleet
    path, floor = tmp_path / "roster.json", tmp_path / "roster_version"
    path.write_bytes(roster.signed(authority))
    live = RosterFile(path, authority.public_key(), "demo")
    clock = Clock()
    verifier, drops = Verifier(live, clock=clock), Drops()
    signer = Signer(keys[2], 2, clock=clock)
    assert isinstance(verifier.decode(signer.seal(VehicleState(2, 1.0, 2.0))), Frame)
    refusals = [
        (roster.signed(Ed25519PrivateKey.generate()), "roster: bad signature"),  # not the authority's
        (roster.signed(authority), "roster: not newer"),                        # the same version again
        (b"{", "roster: unreadable"),
    ]
    for text, reason in refusals:
        path.write_bytes(text)
        assert not live.reload(drops)
        assert drops[reason] == 1 and live.version == 1
    # revocation: version 3 without rover 2, adopted; the verifier built before now drops rover 2
    path.write_bytes(MemberRoster("demo", 3, [m for i, m in roster.members.items() if i != 2]).signed(authority))
    assert live.reload(drops, floor_file=floor) and live.version == 3 and floor.read_text() == "3\n"
    assert verifier.decode(signer.seal(VehicleState(2, 1.0, 2.0))).reason == RejectReason.NOT_PERMITTED
    assert isinstance(verifier.decode(Signer(keys[1], 1, clock=clock).seal(VehicleState(1, 1.0, 2.0))), Frame)
    # an older roster that still lists rover 2 never comes back, nor one below a state directory's floor
    path.write_bytes(MemberRoster("demo", 2, roster.members.values()).signed(authority))
    assert not live.reload(drops) and drops["roster: not newer"] == 2 and 2 not in live.members
    floor.write_text("5\n")
    path.write_bytes(MemberRoster("demo", 4, roster.members.values()).signed(authority))
    assert not live.reload(drops, floor_file=floor) and drops["roster: not newer"] == 3 and live.version == 3


def test_credentials_from_files_check_the_identity_against_the_roster(fleet, tmp_path):
    from comms.auth import issue, security_table
    roster = issue("demo", {1: Role.ROVER, 101: Role.UNIT}, tmp_path / "keys")
    cred = Credentials.from_files(1, **security_table(tmp_path / "keys", 1, Role.ROVER), fleet="demo",
                                  role=Role.ROVER)
    assert cred.roster.members == roster.members
    with pytest.raises(SightlinkError, match="not the key the roster lists"):
        Credentials.from_files(101, **security_table(tmp_path / "keys", 1, Role.ROVER))
    with pytest.raises(SightlinkError, match="is a unit, not a rover"):
        Credentials.from_files(101, **security_table(tmp_path / "keys", 101, Role.UNIT), role=Role.ROVER)
    with pytest.raises(SightlinkError, match="exists"):
        issue("demo", {1: Role.ROVER}, tmp_path / "keys")
    assert oct((tmp_path / "keys" / "rover-1.key").stat().st_mode & 0o777) == "0o600"


def test_values_outside_the_world_are_refused_where_the_world_is_known():
    clock = Clock()
    extent = Extent(0, 0, 100, 100, margin_m=10)
    v = Verifier(KEY, clock=clock, extent=extent)
    s = Signer(KEY, 5, clock=clock)
    assert isinstance(v.decode(s.seal(UnitBeacon(5, 105.0, 50.0))), Frame)
    assert v.decode(s.seal(UnitBeacon(5, 5000.0, 50.0))).reason == RejectReason.OUT_OF_RANGE
    assert isinstance(v.decode(s.seal(UnitBeacon(5, 5000.0, 50.0, fix=0))), Frame)  # no fix: no position
    assert v.decode(s.seal(VehicleState(5, -50.0, 0.0))).reason == RejectReason.OUT_OF_RANGE
    award = AuctionAward(5, 1, 101, AwardKind.AWARDED, 2, 5000.0, 100)
    assert v.decode(s.seal(award)).reason == RejectReason.OUT_OF_RANGE


def test_replay_is_rejected_and_reordering_is_not():
    clock = Clock()
    signer, verifier = Signer(KEY, 5, clock=clock), Verifier(KEY, clock=clock)
    a = signer.seal(beacon())
    clock.t += 10
    b = signer.seal(beacon())
    assert isinstance(verifier.decode(b), Frame)
    assert isinstance(verifier.decode(a), Frame)  # late but fresh, never seen: fine
    for again in (a, b):
        result = verifier.decode(again)
        assert isinstance(result, Rejection) and result.reason == RejectReason.REPLAY
    assert verifier.counts[RejectReason.REPLAY] == 2


def test_stale_and_future_frames_are_rejected():
    clock = Clock()
    verifier = Verifier(KEY, window_ms=30_000, clock=clock, skew_ms=2000)
    signer = Signer(KEY, 5, clock=clock)
    old = signer.seal(beacon(), timestamp_ms=T0 - 30_001)
    future = signer.seal(beacon(), timestamp_ms=T0 + 2001)
    near = signer.seal(beacon(), timestamp_ms=T0 + 2000)
    edge = signer.seal(beacon(), timestamp_ms=T0 - 30_000)
    assert verifier.decode(old).reason == RejectReason.STALE
    assert verifier.decode(future).reason == RejectReason.FUTURE
    assert isinstance(verifier.decode(near), Frame)
    assert isinstance(verifier.decode(edge), Frame)


def test_a_future_stamped_flood_never_touches_the_memory_nor_another_senders_floor():
    # the attack of issue 20: 4,200 frames stamped 29 s ahead filled the memory (4,096) and raised
    # the floor, after which the genuine sender's frames were replays; the same with a memory of 256
    clock = Clock()
    verifier = Verifier(KEY, clock=clock, max_remembered=256)
    flood = Signer(KEY, 5, clock=clock)
    for k in range(300):
        assert verifier.decode(flood.seal(beacon(), timestamp_ms=T0 + 29_000 + k)).reason == RejectReason.FUTURE
    assert verifier._seen == {} and verifier._floor == {}
    genuine = Signer(KEY, 5, clock=clock)
    clock.t += 10
    assert isinstance(verifier.decode(genuine.seal(beacon())), Frame)
    # a member flooding within the skew raises only its own floor
    other = Signer(KEY, 6, clock=clock)
    small = Verifier(KEY, clock=clock, max_remembered=16)
    for k in range(100):
        small.decode(other.seal(beacon(6), timestamp_ms=T0 + 1500))
    assert 5 not in small._floor and isinstance(small.decode(genuine.seal(beacon())), Frame)


def test_without_a_store_frames_signed_before_the_start_are_refused():
    clock = Clock()
    signer = Signer(KEY, 0xFF00, clock=clock)
    part = OrderPart(1, 2, T0 + 60_000, 0, 1, ((1.0, 2.0),))
    before = signer.seal(part)
    clock.t += 5
    fresh = Verifier(KEY, clock=clock, not_before_ms=clock.t)
    assert fresh.decode(before).reason == RejectReason.STALE
    assert isinstance(fresh.decode(signer.seal(part)), Frame)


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
    assert isinstance(verifier.decode(Signer(KEY, 5, clock=clock).seal(beacon(5))), Frame)
    assert isinstance(verifier.decode(Signer(KEY, 6, clock=clock).seal(beacon(6))), Frame)


def test_bounded_memory_never_reopens_a_replay():
    clock = Clock()
    signer, verifier = Signer(KEY, 5, clock=clock), Verifier(KEY, max_remembered=4, clock=clock)
    sent = []
    for i in range(20):
        clock.t += 1
        sent.append(signer.seal(beacon()))
        assert isinstance(verifier.decode(sent[-1]), Frame)
    assert len(verifier._seen[5]) <= 4
    for data in sent:
        assert verifier.decode(data).reason == RejectReason.REPLAY


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=130))
def test_decode_never_raises_and_counts_every_drop(data):
    verifier = Verifier(KEY)
    result = verifier.decode(data)
    assert isinstance(result, (Frame, Rejection))
    assert verifier.rejected + verifier.accepted == 1
    assert verifier.drops.total == verifier.rejected


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 130))
def test_truncated_frames_are_rejected(n):
    clock = Clock()
    data = Signer(KEY, 5, clock=clock).seal(VehicleState(5, 1.0, 2.0, 3.0, seen_units=(1, 2)))
    assume(n < len(data))
    result = Verifier(KEY, clock=clock).decode(data[:n])
    assert isinstance(result, Rejection)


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


def test_hkdf_matches_rfc5869():
    from comms.auth import hkdf
    # RFC 5869, test case 1
    ikm = bytes.fromhex("0b" * 22)
    okm = hkdf(ikm, bytes.fromhex("f0f1f2f3f4f5f6f7f8f9"), 42, salt=bytes.fromhex("000102030405060708090a0b0c"))
    assert okm.hex() == ("3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf"
                         "34007208d5b887185865")
    keys = {public_bytes(bench_private_key(KEY, v)) for v in range(1, 50)}
    assert len(keys) == 49  # every member its own key


def test_replay_memory_survives_a_restart_and_a_clock_step_back(tmp_path):
    # (#4) the same recorded frame: after a restart of the receiver, and after its clock
    # stepped back 21 s, it is still a replay (or stale), never accepted again
    t = [1_700_000_000_000]
    frame = Signer(KEY, 9, clock=lambda: t[0]).seal(OrderAck(1, 9, 1, 1, True))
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
    # without a store but with the process start as the floor, a restarted receiver refuses it
    assert Verifier(KEY, clock=lambda: t[0], not_before_ms=t[0]).decode(frame).reason == RejectReason.STALE
