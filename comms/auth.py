"""Authentication of frames: every member signs as itself (Ed25519), receivers check who may say what.

Identities: every member of the fleet — rover, unit, ground station — holds its own Ed25519
private key (RFC 8032, from the `cryptography` library) and signs every frame it sends. A
receiver checks the signature against the member's public key in the fleet's *roster*, a
JSON file listing (id, role, public key) for every member, with a version, signed by the
fleet authority's own Ed25519 key (`MemberRoster`; `sightlink-gs fleet keys` issues the
authority key, each member's identity and the signed roster). The authority's private key
stays with the operator, off every vehicle; members hold only its public key. Revoking a
member is a new roster without it and with a higher version; a daemon with a state
directory remembers the highest version it accepted and refuses an older roster. A running
daemon reads its roster file again on SIGHUP (`RosterFile.reload`): it adopts the file only
when the authority signed it and its version is higher, and otherwise logs, counts the drop
("roster: ...") and keeps the roster it has; every verifier built from the daemon's credentials
checks against the adopted roster from the next frame on.

Who may say what (`PERMITTED`, checked in `Verifier.decode` before the message reaches any
handler): a unit only its own beacon (`beacon.unit_id == sender`); a rover only its own state,
its answers to orders and their progress (`vehicle_id == sender`), validity queries and
replies, the reports of the rounds it initiated (`initiator == sender`), bids and answers, and
the calls and awards of the auctions it runs (`auctioneer == sender`; an award of kind
AWARDED that a rover forwards to a later caller is the one exception, and `comms.auction`
lets such a copy cancel, never move anyone); only a ground station order parts. No member
holds a key that signs for another, so a captured rover or unit can speak only as itself.
(This is the promise of MAVLink 2 signing per link and of DDS-Security's per-participant
identities, applied per member.)

Bench mode: without identity files, one shared secret (`key_hex` / `key_file`, the old fleet
master key) stands for the whole fleet: each member's key is derived from it
(`bench_private_key`, HKDF-SHA256 of RFC 5869), and `BenchRoster` derives any member's public
key on demand (roles by id range: ground stations from 0xFF00). Anyone holding that secret can speak for every
member: fine on a bench or in a simulation, never in the field (daemons warn).

Every frame (layout in `comms.codec`) carries its sender id, a sequence number and a
millisecond timestamp in the header, and ends with `SIG_SIZE` = 64 bytes of Ed25519 signature
over header ‖ body. Frames of up to 118 bytes cross an XBee by link-layer fragmentation
(`comms.xbee_transport`).

Freshness and replay (`Verifier`): a frame stamped more than `skew_ms` (default 2 s) ahead of
the receiver's clock is dropped before it touches the replay memory, and one older than
`window_ms` (default 30 s) behind the newest time the receiver has seen is stale. Inside the
window each (timestamp, sequence) pair of a sender is accepted once. The pairs remembered
per sender are capped; an eviction raises *that sender's* floor only (every pair not newer is
a replay), and only an authentic frame of that sender reaches its memory, so a member can
flood only its own memory, and then for at most `skew_ms`. With a `ReplayStore` the memory
survives a restart (a file in the daemon's state directory); without one, `not_before_ms`
(the process start) refuses what was signed before, so a replay after a restart fails too.

Values (`comms.codec` range-checks every field; `Verifier` with `extent` also checks
coordinates against the world's bounds plus a margin, and costs against its size).

`Verifier.decode` never raises: it returns a `comms.codec.Frame` or a `comms.codec.Rejection`
and counts it in `drops` (`comms.drops.Drops`, by reason); `Verifier.subscribe` is the one
path every handler goes through: decode, check the message kind, then call the handler.

Complexity: one Ed25519 verification (≈ 0.1 ms) and O(frame length) per frame; memory
O(members · max_remembered).
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import hashlib
import hmac
import json
import logging
import os
import stat
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from comms import codec
from comms.codec import FORMAT_VERSION, HEADER_SIZE, MAX_FRAME, SIG_SIZE, Frame, RejectReason, Rejection
from comms.drops import Drops
from comms.messages import (
    AuctionAnswer, AuctionAward, AuctionBid, AuctionCall, AwardKind, Message, OrderAck, OrderPart,
    OrderProgress, OrderRefusal, UnitBeacon, ValidityQuery, ValidityReply, ValidityReport, VehicleState,
)
from planning.errors import SightlinkError
from planning.inputs import loads_json, read_text

log = logging.getLogger(__name__)

#: shortest shared secret accepted (bench mode), bytes
MIN_KEY_BYTES = 16
#: an Ed25519 private key (its seed) and public key, bytes
KEY_BYTES = 32
#: largest key file read (a hex key with comments fits easily)
MAX_KEY_FILE = 4096
#: largest roster file read
MAX_ROSTER_FILE = 1 << 20
#: default allowance for a sender's clock ahead of the receiver's, ms
DEFAULT_SKEW_MS = 2000
#: ids from here on are ground stations (comms.fleet.GROUND_STATION_ID is the first)
FIRST_STATION_ID = 0xFF00


class Role(enum.Enum):
    ROVER = "rover"
    UNIT = "unit"
    GROUND_STATION = "ground_station"


def now_ms() -> int:
    return time.time_ns() // 1_000_000


# ---------------------------------------------------------------- key files


def check_key(key: bytes) -> bytes:
    if len(key) < MIN_KEY_BYTES:
        raise SightlinkError(f"the fleet key must be at least {MIN_KEY_BYTES} bytes, got {len(key)}")
    return bytes(key)


def parse_key(text: str, source: str = "fleet key") -> bytes:
    """A key written as hex (whitespace ignored)."""
    try:
        key = bytes.fromhex("".join(text.split()))
    except ValueError:
        raise SightlinkError(f"{source}: expected the key as hexadecimal digits") from None
    try:
        return check_key(key)
    except SightlinkError as exc:
        raise SightlinkError(f"{source}: {exc}") from None


def load_key(path: str | os.PathLike, what: str = "key file") -> bytes:
    """Read a secret hex key file (e.g. made by `sightlink-gs fleet keys`).

    A file that its group or others may read or write is refused: a key others can read is
    no longer a secret, and a warning is easy to miss.
    """
    p = Path(path)
    text = read_text(p, what=what, max_bytes=MAX_KEY_FILE)
    try:
        mode = os.stat(p).st_mode
    except OSError as exc:
        raise SightlinkError(f"{what} {p}: {exc.strerror}") from None
    if mode & 0o077:
        raise SightlinkError(f"{what} {p}: mode {stat.S_IMODE(mode):04o} lets group or others read or "
                             f"write it; chmod 600 {p}")
    return parse_key(text, f"{what} {p}")


def write_key(path: str | os.PathLike, key: bytes, mode: int = 0o600) -> None:
    """Write a key as hex to a new file of `mode` (never over an existing file)."""
    fd = os.open(os.fspath(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def generate_key() -> bytes:
    return os.urandom(32)


def hkdf(master: bytes, info: bytes, length: int = 32, salt: bytes = b"sightlink fleet keys v1") -> bytes:
    """HKDF-SHA256 (RFC 5869): extract with `salt`, expand with `info`."""
    prk = hmac.new(salt, master, hashlib.sha256).digest()
    out, block = b"", b""
    for counter in range(1, -(-length // 32) + 1):
        block = hmac.new(prk, block + info + bytes([counter]), hashlib.sha256).digest()
        out += block
    return out[:length]


def fleet_key(master: bytes) -> bytes:
    """Bench mode: the shared secret every member's key is derived from (`bench_private_key`)."""
    return hkdf(check_key(master), b"fleet")


def private_key(seed: bytes, what: str = "identity") -> Ed25519PrivateKey:
    if len(seed) != KEY_BYTES:
        raise SightlinkError(f"{what}: an Ed25519 private key is {KEY_BYTES} bytes, got {len(seed)}")
    return Ed25519PrivateKey.from_private_bytes(seed)


def public_bytes(key: Ed25519PrivateKey | Ed25519PublicKey) -> bytes:
    pub = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    return pub.public_bytes(Encoding.Raw, PublicFormat.Raw)


def seed_bytes(key: Ed25519PrivateKey) -> bytes:
    from cryptography.hazmat.primitives.serialization import NoEncryption, PrivateFormat
    return key.private_bytes(Encoding.Raw, PrivateFormat.Raw, NoEncryption())


def bench_private_key(secret: bytes, member: int) -> Ed25519PrivateKey:
    """Bench mode: member `member`'s key, derived from the shared secret."""
    if not 0 <= member <= 0xFFFF:
        raise SightlinkError(f"member id must be in 0..65535, got {member}")
    return private_key(hkdf(check_key(secret), b"identity:%d" % member))


def load_identity(path: str | os.PathLike) -> Ed25519PrivateKey:
    """A member's private key file (hex of the 32-byte Ed25519 seed, mode 0600)."""
    p = Path(path)
    return private_key(load_key(p, "identity file"), f"identity file {p}")


def load_public_key(path: str | os.PathLike, what: str = "authority public key file") -> Ed25519PublicKey:
    """A public key file (hex of 32 bytes; not secret, any mode)."""
    p = Path(path)
    text = read_text(p, what=what, max_bytes=MAX_KEY_FILE)
    try:
        raw = bytes.fromhex("".join(text.split()))
    except ValueError:
        raise SightlinkError(f"{what} {p}: expected the key as hexadecimal digits") from None
    if len(raw) != KEY_BYTES:
        raise SightlinkError(f"{what} {p}: an Ed25519 public key is {KEY_BYTES} bytes, got {len(raw)}")
    return Ed25519PublicKey.from_public_bytes(raw)


# ---------------------------------------------------------------- rosters


@dataclasses.dataclass(frozen=True)
class Member:
    member_id: int
    role: Role
    public_key: bytes


_ROSTER_DOMAIN = b"sightlink roster v1\0"


def _roster_body(fleet: str, version: int, members: Iterable[Member]) -> bytes:
    items = [{"id": m.member_id, "role": m.role.value, "public_key": m.public_key.hex()}
             for m in sorted(members, key=lambda m: m.member_id)]
    return json.dumps({"fleet": fleet, "version": version, "members": items}, sort_keys=True,
                      separators=(",", ":")).encode()


class RosterSignatureError(SightlinkError):
    """A roster file whose signature does not verify under the fleet authority's key."""


class MemberRoster:
    """Every member's id, role and public key, as the fleet authority signed them."""

    def __init__(self, fleet: str, version: int, members: Iterable[Member]) -> None:
        self.fleet, self.version = fleet, version
        self.members = {m.member_id: m for m in members}
        self._keys = {i: Ed25519PublicKey.from_public_bytes(m.public_key) for i, m in self.members.items()}

    def public_key(self, member: int, role: Role) -> Ed25519PublicKey | None:
        """The key that signs for `member` in `role`; None when it holds no such role."""
        m = self.members.get(member)
        return self._keys[member] if m is not None and m.role == role else None

    def ids(self, role: Role) -> tuple[int, ...]:
        return tuple(sorted(i for i, m in self.members.items() if m.role == role))

    def signed(self, authority: Ed25519PrivateKey) -> bytes:
        """The roster file's bytes, signed by `authority`."""
        body = _roster_body(self.fleet, self.version, self.members.values())
        signature = authority.sign(_ROSTER_DOMAIN + body)
        doc = json.loads(body)
        doc["signature"] = signature.hex()
        return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()

    @classmethod
    def parse(cls, text: str, authority: Ed25519PublicKey, source: str = "roster") -> "MemberRoster":
        doc = loads_json(text, what=source, max_depth=6)
        try:
            fleet, version, signature = doc["fleet"], doc["version"], bytes.fromhex(doc["signature"])
            members = []
            for item in doc["members"]:
                raw = bytes.fromhex(item["public_key"])
                ident = item["id"]
                if not isinstance(ident, int) or isinstance(ident, bool) or not 0 <= ident <= 0xFFFF \
                        or len(raw) != KEY_BYTES:
                    raise ValueError(item)
                members.append(Member(ident, Role(item["role"]), raw))
            if not isinstance(fleet, str) or not isinstance(version, int) or isinstance(version, bool) \
                    or version < 0 or len({m.member_id for m in members}) != len(members):
                raise ValueError("header")
        except (KeyError, TypeError, ValueError, AttributeError):
            raise SightlinkError(f"{source}: not a roster (fleet, version, members with id, role and "
                                 f"public_key, signature)") from None
        try:
            authority.verify(signature, _ROSTER_DOMAIN + _roster_body(fleet, version, members))
        except InvalidSignature:
            raise RosterSignatureError(f"{source}: the signature does not verify under the authority's key") from None
        return cls(fleet, version, members)


def load_roster(path: str | os.PathLike, authority: Ed25519PublicKey, fleet: str | None = None,
                floor_file: str | os.PathLike | None = None) -> MemberRoster:
    """A signed roster file, checked under the authority's key (and against `fleet`).

    With `floor_file` (in a daemon's state directory), a roster older than the newest one
    accepted before is refused, and a newer one raises the floor: revocation cannot be undone
    by putting an old roster back.
    """
    p = Path(path)
    roster = MemberRoster.parse(read_text(p, what="roster", max_bytes=MAX_ROSTER_FILE), authority, f"roster {p}")
    if fleet is not None and roster.fleet != fleet:
        raise SightlinkError(f"roster {p}: for fleet {roster.fleet!r}, not {fleet!r}")
    if floor_file is not None:
        keep_roster_floor(Credentials(0, None, roster), floor_file)
    return roster


class RosterFile:
    """The roster a daemon checks frames against, read from its file and read again on demand.

    It answers like the `MemberRoster` it holds (`current`); verifiers share this object, so
    adopting a newer roster (`reload`) changes what every one of them accepts. A file is
    adopted only when it verifies under the authority's key, is for the same fleet and has a
    higher version: an attacker who can write the file can neither forge a roster nor bring
    back a revoked member with an older one.
    """

    def __init__(self, path: str | os.PathLike, authority: Ed25519PublicKey, fleet: str | None = None,
                 floor_file: str | os.PathLike | None = None) -> None:
        self.path, self.authority = Path(path), authority
        self.current = load_roster(self.path, authority, fleet, floor_file)
        self.fleet_name = fleet

    @property
    def fleet(self) -> str:
        return self.current.fleet

    @property
    def version(self) -> int:
        return self.current.version

    @property
    def members(self) -> dict[int, Member]:
        return self.current.members

    def public_key(self, member: int, role: Role) -> Ed25519PublicKey | None:
        return self.current.public_key(member, role)

    def ids(self, role: Role) -> tuple[int, ...]:
        return self.current.ids(role)

    def reload(self, drops: Drops | None = None, floor_file: str | os.PathLike | None = None,
               own: int | None = None) -> bool:
        """Read the file again; adopt it if it is newer and signed by the authority. True when adopted.

        A refused file is logged and counted in `drops` ("roster: bad signature", "roster: not
        newer", "roster: unreadable") and the roster in use stays. `floor_file` (a state
        directory's) is raised to the adopted version. `own`: this member's id, to warn when
        the new roster no longer lists it (it has been revoked: others now drop its frames).
        """
        drops = drops if drops is not None else Drops()
        try:
            new = load_roster(self.path, self.authority, self.fleet_name or self.current.fleet)
        except RosterSignatureError as exc:
            return self._refuse(drops, "roster: bad signature", str(exc))
        except SightlinkError as exc:
            return self._refuse(drops, "roster: unreadable", str(exc))
        if new.version <= self.current.version:
            return self._refuse(drops, "roster: not newer",
                                f"{self.path}: version {new.version}, in use {self.current.version}")
        if floor_file is not None:
            try:
                keep_roster_floor(Credentials(0, None, new), floor_file)
            except SightlinkError as exc:  # below the version a state directory accepted before
                return self._refuse(drops, "roster: not newer", str(exc))
            except OSError as exc:  # revocation still takes effect now; the floor is raised next time
                log.warning("roster version floor %s not saved: %s", floor_file, exc)
        gone = sorted(set(self.current.members) - set(new.members))
        self.current = new
        log.warning("roster %s: version %d adopted (%d members; no longer listed: %s)", self.path, new.version,
                    len(new.members), gone or "none")
        if own is not None and own not in new.members:
            log.error("roster %s: version %d no longer lists this member (%d): the fleet drops its frames",
                      self.path, new.version, own)
        return True

    def _refuse(self, drops: Drops, reason: str, detail: str) -> bool:
        drops.count(reason, detail)
        log.warning("roster not reloaded, version %d kept: %s", self.current.version, detail)
        return False


def reload_roster(credentials: "Credentials", drops: Drops | None = None,
                  floor_file: str | os.PathLike | None = None) -> bool:
    """A daemon's SIGHUP: `RosterFile.reload` of its credentials' roster (bench mode: nothing to read)."""
    if not isinstance(credentials.roster, RosterFile):
        log.warning("SIGHUP: no roster file to reload (bench mode)")
        return False
    return credentials.roster.reload(drops, floor_file, own=credentials.member_id)


class BenchRoster:
    """Bench mode: every member's key derived from one shared secret. Roles follow the id
    ranges: ids from FIRST_STATION_ID on are ground stations, the others rovers or units."""

    fleet = None
    version = 0

    def __init__(self, secret: bytes) -> None:
        self._secret = check_key(secret)
        self._cache: dict[int, Ed25519PublicKey] = {}

    def public_key(self, member: int, role: Role) -> Ed25519PublicKey | None:
        if not 0 <= member <= 0xFFFF or (member >= FIRST_STATION_ID) != (role == Role.GROUND_STATION):
            return None
        key = self._cache.get(member)
        if key is None:
            if len(self._cache) > 4096:
                self._cache.clear()
            key = self._cache[member] = bench_private_key(self._secret, member).public_key()
        return key


AnyRoster = MemberRoster | RosterFile | BenchRoster


@dataclasses.dataclass(frozen=True)
class Credentials:
    """What one member holds: its id, its private key, the roster it checks others against.

    `bench` is True when everything comes from one shared secret (`BenchRoster`).
    """

    member_id: int
    key: Ed25519PrivateKey = dataclasses.field(repr=False)
    roster: Any = dataclasses.field(repr=False)
    bench: bool = False

    @classmethod
    def from_secret(cls, master: bytes, member_id: int) -> "Credentials":
        """Bench mode, from the fleet master key (the old one-key set-up)."""
        secret = fleet_key(master)
        return cls(member_id, bench_private_key(secret, member_id), BenchRoster(secret), True)

    @classmethod
    def from_files(cls, member_id: int, identity_file: str | os.PathLike, roster_file: str | os.PathLike,
                   authority_file: str | os.PathLike, fleet: str | None = None,
                   floor_file: str | os.PathLike | None = None, role: Role | None = None) -> "Credentials":
        key = load_identity(identity_file)
        roster = RosterFile(roster_file, load_public_key(authority_file), fleet, floor_file)
        member = roster.members.get(member_id)
        if member is None:
            raise SightlinkError(f"roster {roster_file}: member {member_id} is not in it (revoked?)")
        if member.public_key != public_bytes(key):
            raise SightlinkError(f"identity file {identity_file}: not the key the roster lists for member {member_id}")
        if role is not None and member.role != role:
            raise SightlinkError(f"roster {roster_file}: member {member_id} is a {member.role.value}, "
                                 f"not a {role.value}")
        return cls(member_id, key, roster)

    def signer(self, clock: Callable[[], int] = now_ms) -> "Signer":
        return Signer(self.key, self.member_id, clock)

    def verifier(self, **kwargs) -> "Verifier":
        return Verifier(self.roster, **kwargs)


def roster_of(key: AnyRoster | Credentials | bytes) -> AnyRoster:
    """A roster from what a caller holds: a roster, credentials, or (bench) a shared secret."""
    if isinstance(key, Credentials):
        return key.roster
    if isinstance(key, (bytes, bytearray)):
        return BenchRoster(bytes(key))
    return key


# ---------------------------------------------------------------- who may say what


def _own(field: str) -> Callable[[Any, int], bool]:
    return lambda m, sender: getattr(m, field) == sender


def _award_rule(m: AuctionAward, sender: int) -> bool:
    # an auctioneer's own decision, or an AWARDED copy forwarded to a later caller (it only cancels)
    return m.auctioneer == sender or m.kind == AwardKind.AWARDED


#: message type → (the role that may send it, the rule tying its content to the sender)
PERMITTED: dict[type, tuple[Role, Callable[[Any, int], bool]]] = {
    VehicleState: (Role.ROVER, _own("vehicle_id")),
    UnitBeacon: (Role.UNIT, _own("unit_id")),
    OrderPart: (Role.GROUND_STATION, lambda m, s: True),
    OrderAck: (Role.ROVER, _own("vehicle_id")),
    OrderProgress: (Role.ROVER, _own("vehicle_id")),
    OrderRefusal: (Role.ROVER, _own("vehicle_id")),
    ValidityQuery: (Role.ROVER, lambda m, s: True),
    ValidityReply: (Role.ROVER, lambda m, s: True),
    ValidityReport: (Role.ROVER, _own("initiator")),
    AuctionCall: (Role.ROVER, _own("auctioneer")),
    AuctionBid: (Role.ROVER, lambda m, s: True),
    AuctionAward: (Role.ROVER, _award_rule),
    AuctionAnswer: (Role.ROVER, lambda m, s: True),
}


@dataclasses.dataclass(frozen=True)
class Extent:
    """Where coordinates may lie: the world's bounds grown by `margin_m`; costs up to
    `cost_factor` times the bounds' perimeter."""

    x0: float
    y0: float
    x1: float
    y1: float
    margin_m: float = 100.0
    cost_factor: float = 4.0

    @classmethod
    def of(cls, world, margin_m: float = 100.0) -> "Extent":
        x0, y0, x1, y1 = world.bounds if hasattr(world, "bounds") else world.boundary.bounds
        return cls(float(x0), float(y0), float(x1), float(y1), margin_m)

    def holds(self, x: float | None, y: float | None) -> bool:
        if x is None or y is None:
            return True
        m = self.margin_m
        return self.x0 - m <= x <= self.x1 + m and self.y0 - m <= y <= self.y1 + m

    @property
    def max_cost(self) -> float:
        return self.cost_factor * 2 * ((self.x1 - self.x0) + (self.y1 - self.y0) + 4 * self.margin_m)


def out_of_extent(message: Message, extent: Extent) -> str | None:
    """Why `message` lies outside the world (None: it does not)."""
    if isinstance(message, VehicleState) and not extent.holds(message.x, message.y):
        return "vehicle position outside the world"
    if isinstance(message, UnitBeacon) and message.fix and not extent.holds(message.x, message.y):
        return "unit position outside the world"
    if isinstance(message, (AuctionBid, AuctionAward)) and message.cost > extent.max_cost:
        return f"cost {message.cost:g} m longer than any path in the world ({extent.max_cost:g} m)"
    return None


# ---------------------------------------------------------------- signing and checking


class Signer:
    """Seals messages from one member: header fields, then its Ed25519 signature.

    `key` is the member's private key, or (bench mode) the shared secret it is derived from.
    The sequence number counts frames from this signer (wrapping at 2³²); the timestamp comes
    from `clock` (ms since the epoch). A daemon shares one signer among its parts.
    """

    def __init__(self, key: Ed25519PrivateKey | bytes, sender: int, clock: Callable[[], int] = now_ms) -> None:
        self._key = key if isinstance(key, Ed25519PrivateKey) else bench_private_key(bytes(key), sender)
        self.sender = sender
        self._clock = clock
        self._seq = 0

    def seal(self, message: Message, timestamp_ms: int | None = None) -> bytes:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        ts = self._clock() if timestamp_ms is None else timestamp_ms
        frame = codec.encode(message, self.sender, self._seq, ts)
        return frame + self._key.sign(frame)

    def sign(self, data: bytes) -> bytes:
        """A detached signature of `data` by this member (`comms.station`'s JSON)."""
        return self._key.sign(data)


class ReplayStore:
    """What a `Verifier` remembers, kept in one JSON file that is replaced atomically."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def load(self) -> tuple[int, dict[int, list[tuple[int, int]]], dict[int, tuple[int, int]]]:
        """(high-water ms, seen pairs per sender, floor per sender); empty when there is no file."""
        if not self.path.exists():
            return 0, {}, {}
        data = loads_json(read_text(self.path, what="replay memory", max_bytes=8 << 20),
                          what=f"replay memory {self.path}", max_depth=8)
        try:
            high = int(data["high_water_ms"])
            seen = {int(k): [(int(t), int(q)) for t, q in v] for k, v in data["seen"].items()}
            floor = {int(k): (int(v[0]), int(v[1])) for k, v in data["floor"].items()}
        except (KeyError, TypeError, ValueError, AttributeError):
            raise SightlinkError(f"replay memory {self.path}: not the expected layout; "
                                 f"remove it only if the fleet's keys are also replaced") from None
        return high, seen, floor

    def save(self, high: int, seen: dict, floor: dict) -> None:
        data = {"high_water_ms": high, "seen": {str(k): [list(p) for p in v] for k, v in seen.items()},
                "floor": {str(k): list(v) for k, v in floor.items()}}
        tmp = self.path.with_name(self.path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)


class Verifier:
    """Checks frames — signature, the signer's role and right to say it, values, freshness —
    and remembers what it accepted.

    `roster` gives each member's public key by role (`MemberRoster`, `BenchRoster`, or a
    shared secret for bench mode). `drops` tallies rejections by reason (`drops.totals`),
    `counts` by `RejectReason`; `accepted` counts frames let through. `extent` (the world's)
    adds the coordinate and cost checks. With `store`, the memory survives restarts: saved
    after every accepted frame, or with `autosave` False only when `save()` is called (a
    daemon saves before it acts on what it accepted, off its event loop). `not_before_ms`
    refuses frames stamped earlier (a daemon without a store passes its start time).
    """

    def __init__(self, roster: AnyRoster | Credentials | bytes, window_ms: int = 30_000,
                 max_remembered: int = 4096, clock: Callable[[], int] = now_ms,
                 store: ReplayStore | None = None, autosave: bool = True, *,
                 skew_ms: int = DEFAULT_SKEW_MS, not_before_ms: int | None = None,
                 extent: Extent | None = None, drops: Drops | None = None, stream: str = "") -> None:
        self.roster = roster_of(roster)
        self.autosave = autosave
        self.window_ms = window_ms
        self.skew_ms = min(skew_ms, window_ms)
        self.max_remembered = max_remembered
        self.not_before_ms = not_before_ms
        self.extent = extent
        self.drops = drops if drops is not None else Drops()
        self.stream = stream
        self._clock = clock
        # per sender: (timestamp, seq) pairs accepted inside the window, oldest first,
        # and the newest pair ever evicted (anything not newer is a replay)
        self._seen: dict[int, collections.OrderedDict[tuple[int, int], None]] = {}
        self._floor: dict[int, tuple[int, int]] = {}
        self._high = 0  # the newest receiver time ever seen, ms
        self._store = store
        if store is not None:
            self._high, seen, self._floor = store.load()
            self._seen = {k: collections.OrderedDict((tuple(p), None) for p in v) for k, v in seen.items()}
        self.counts: collections.Counter[RejectReason] = collections.Counter()
        self.accepted = 0

    @property
    def rejected(self) -> int:
        return sum(self.counts.values())

    def decode(self, data: bytes, now: int | None = None) -> Frame | Rejection:
        """The authenticated, permitted frame in `data`, or the counted reason it was dropped. Never raises."""
        try:
            result = self._decode(bytes(data), self._clock() if now is None else now)
        except Exception as exc:  # noqa: BLE001 - never raise on network input
            log.debug("frame check failed", exc_info=True)
            result = Rejection(RejectReason.BAD_BYTES, f"{type(exc).__name__}: {exc}")
        if isinstance(result, Rejection):
            self.reject(result)
        else:
            self.accepted += 1
        return result

    def reject(self, rejection: Rejection) -> None:
        """Count a drop (also for checks a handler makes after `decode`)."""
        self.counts[rejection.reason] += 1
        self.drops.count(f"{self.stream}: {rejection.reason.value}" if self.stream else rejection.reason.value,
                         rejection.detail)

    def _decode(self, data: bytes, now: int) -> Frame | Rejection:
        if len(data) < HEADER_SIZE + SIG_SIZE:
            return Rejection(RejectReason.TRUNCATED, f"{len(data)} bytes")
        if len(data) > MAX_FRAME:
            return Rejection(RejectReason.OVERSIZE, f"{len(data)} bytes, at most {MAX_FRAME}")
        if data[0] != FORMAT_VERSION:
            return Rejection(RejectReason.WRONG_VERSION, f"version {data[0]}")
        body, signature = data[:-SIG_SIZE], data[-SIG_SIZE:]
        kind = codec.type_of(data[1])
        if kind is None:
            return Rejection(RejectReason.UNKNOWN_TYPE, f"type {data[1]}")
        role, rule = PERMITTED[kind]
        sender = int.from_bytes(data[2:4], "little")
        key = self.roster.public_key(sender, role)
        if key is None:
            return Rejection(RejectReason.NOT_PERMITTED, f"member {sender} may not send {kind.__name__} "
                                                         f"(a {role.value}'s)")
        try:
            key.verify(signature, body)
        except InvalidSignature:
            return Rejection(RejectReason.BAD_SIGNATURE, f"not signed by member {sender}")
        frame = codec.decode(body)
        if isinstance(frame, Rejection):
            return frame
        if not rule(frame.message, sender):
            return Rejection(RejectReason.NOT_PERMITTED, f"member {sender} speaking for another in "
                                                         f"{kind.__name__}")
        if self.extent is not None and (why := out_of_extent(frame.message, self.extent)) is not None:
            return Rejection(RejectReason.OUT_OF_RANGE, why)
        # freshness before memory: a frame from the future never touches what is remembered
        if frame.timestamp_ms > now + self.skew_ms:
            return Rejection(RejectReason.FUTURE, f"timestamp {frame.timestamp_ms - now:+d} ms from now")
        high = max(self._high, now)
        if frame.timestamp_ms < high - self.window_ms or \
                self.not_before_ms is not None and frame.timestamp_ms < self.not_before_ms:
            return Rejection(RejectReason.STALE, f"timestamp {frame.timestamp_ms - now:+d} ms from now")
        stamp = (frame.timestamp_ms, frame.seq)
        seen = self._seen.setdefault(frame.sender, collections.OrderedDict())
        floor = self._floor.get(frame.sender)
        if stamp in seen or floor is not None and stamp <= floor:
            return Rejection(RejectReason.REPLAY, f"sender {frame.sender} seq {frame.seq}")
        seen[stamp] = None
        self._high = high
        self._prune(frame.sender, seen, high)
        if self._store is not None and self.autosave:
            self.save()
        return frame

    def subscribe(self, transport, key: str, on_message: Callable[[Frame, str], None],
                  kinds: type | tuple[type, ...]) -> Any:
        """Subscribe `on_message(frame, key)` to `key` for authentic frames of `kinds` only:
        the one path from the transport to a handler; every other frame is counted and dropped."""
        return transport.subscribe(key, lambda k, payload: self.deliver(k, payload, on_message, kinds))

    def deliver(self, key: str, payload: bytes, on_message: Callable[[Frame, str], None],
                kinds: type | tuple[type, ...]) -> Frame | None:
        """Check `payload` and hand it to `on_message` if it is an authentic frame of `kinds`."""
        frame = self.check(payload, kinds)
        if isinstance(frame, Rejection):
            return None
        on_message(frame, key)
        return frame

    def check(self, payload: bytes, kinds: type | tuple[type, ...]) -> Frame | Rejection:
        """The authentic frame of `kinds` in `payload`, or why not (the drop counted)."""
        frame = self.decode(payload)
        if isinstance(frame, Rejection):
            return frame
        if not isinstance(frame.message, kinds):
            rejection = Rejection(RejectReason.UNEXPECTED, type(frame.message).__name__)
            self.reject(rejection)
            return rejection
        return frame

    def snapshot(self) -> tuple[int, dict, dict]:
        """A copy of the memory, for `ReplayStore.save` (possibly in another thread)."""
        return self._high, {k: list(v) for k, v in self._seen.items()}, dict(self._floor)

    def save(self, snapshot: tuple[int, dict, dict] | None = None) -> None:
        if self._store is not None:
            self._store.save(*(snapshot or self.snapshot()))

    def _prune(self, sender: int, seen: collections.OrderedDict, now: int) -> None:
        # pairs older than the window are covered by the staleness check; forget them
        while seen and next(iter(seen))[0] < now - self.window_ms:
            seen.popitem(last=False)
        while len(seen) > self.max_remembered:
            stamp, _ = seen.popitem(last=False)
            self._floor[sender] = max(self._floor.get(sender, stamp), stamp)



# ---------------------------------------------------------------- a daemon's [security] table

#: keys of a daemon's [security] table that name its credentials
SECURITY_KEYS: dict[str, type] = {"identity_file": str, "roster_file": str, "authority_file": str,
                                  "key_file": str, "key_hex": str}
_FILES = ("identity_file", "roster_file", "authority_file")


def credentials_from_table(sec: dict, member_id: int, role: Role, path_of: Callable[[str, str], Path],
                           fail: Callable[[str, str], Exception], fleet: str | None = None,
                           prefix: str = "security.") -> Credentials:
    """A daemon's credentials from its [security] table, the same way in every daemon.

    identity_file, roster_file and authority_file (issued by `sightlink-gs fleet keys`): the
    member's own key, the signed roster and the authority's public key. Or, bench mode only,
    exactly one of key_file / key_hex: the fleet master key, from which every member's key is
    derived. `path_of(value, key)` resolves a path; `fail(key, message)` builds the error.
    """
    files = [k for k in _FILES if k in sec]
    bench = [k for k in ("key_file", "key_hex") if k in sec]
    if files and bench or len(bench) > 1:
        raise fail(prefix.rstrip("."), "set identity_file, roster_file and authority_file, or (bench only) "
                                        "one of key_file and key_hex")
    if files:
        if len(files) != len(_FILES):
            raise fail(prefix.rstrip("."), "identity_file, roster_file and authority_file go together")
        paths = [path_of(sec[k], prefix + k) for k in _FILES]
        try:
            return Credentials.from_files(member_id, *paths, fleet=fleet, role=role)
        except SightlinkError as exc:
            raise fail(prefix.rstrip("."), str(exc)) from None
    if not bench:
        raise fail(prefix.rstrip("."), "set identity_file, roster_file and authority_file "
                                        "(sightlink-gs fleet keys), or (bench only) one of key_file and key_hex")
    try:
        master = (load_key(path_of(sec["key_file"], prefix + "key_file"), "fleet master key file")
                  if "key_file" in sec else parse_key(sec["key_hex"], prefix + "key_hex"))
    except SightlinkError as exc:
        raise fail(prefix + bench[0], str(exc)) from None
    return Credentials.from_secret(master, member_id)


def keep_roster_floor(credentials: Credentials, floor_file: str | os.PathLike) -> None:
    """Refuse a roster older than the newest one accepted before (kept in `floor_file`)."""
    roster = credentials.roster
    if not isinstance(roster, (MemberRoster, RosterFile)):
        return
    floor_path = Path(floor_file)
    floor = 0
    if floor_path.exists():
        try:
            floor = int(read_text(floor_path, what="roster version floor", max_bytes=64).strip())
        except ValueError:
            raise SightlinkError(f"{floor_path}: not a roster version number") from None
    if roster.version < floor:
        raise SightlinkError(f"the roster's version {roster.version} is older than version {floor} accepted "
                             f"before (a revoked member may be in it); install the newest roster")
    if roster.version > floor or not floor_path.exists():
        tmp = floor_path.with_name(floor_path.name + ".tmp")
        tmp.write_text(f"{roster.version}\n")
        os.replace(tmp, floor_path)


#: the file name prefix of each role's identity file (`issue`)
FILE_PREFIX = {Role.ROVER: "rover", Role.UNIT: "unit", Role.GROUND_STATION: "gs"}


def identity_path(out: str | os.PathLike, member: int, role: Role) -> Path:
    return Path(out) / f"{FILE_PREFIX[role]}-{member}.key"


def issue(fleet: str, members: dict[int, Role], out: str | os.PathLike,
          authority: Ed25519PrivateKey | None = None, kept: Iterable[Member] = (),
          version: int = 1) -> MemberRoster:
    """Issue identities: a new key for every member of `members` not in `kept`, the roster
    (version `version`) signed by `authority` (a new one, written to out/authority.key, when
    None), and out/authority.pub. `out` is created (mode 0700); no file is ever overwritten."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SightlinkError(f"{out}: not a directory")
    kept = {m.member_id: m for m in kept}
    files: dict[Path, tuple[bytes, int]] = {}
    if authority is None:
        authority = private_key(generate_key())
        files[out / "authority.key"] = ((seed_bytes(authority).hex() + "\n").encode(), 0o600)
    fresh = []
    for i, role in sorted(members.items()):
        if i in kept:
            fresh.append(kept[i])
            continue
        key = private_key(generate_key())
        files[identity_path(out, i, role)] = ((seed_bytes(key).hex() + "\n").encode(), 0o600)
        fresh.append(Member(i, role, public_bytes(key)))
    roster = MemberRoster(fleet, version, fresh)
    files[out / "authority.pub"] = ((public_bytes(authority).hex() + "\n").encode(), 0o644)
    files[out / "roster.json"] = (roster.signed(authority), 0o644)
    for path in files:
        if path.exists():
            raise SightlinkError(f"{path} exists; remove it first (keys are never overwritten)")
    try:
        out.mkdir(mode=0o700, parents=True, exist_ok=True)
        for path, (data, mode) in files.items():
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
    except OSError as exc:
        raise SightlinkError(f"cannot write into {out}: {exc.strerror}") from None
    return roster


def security_table(out: str | os.PathLike, member: int, role: Role) -> dict[str, str]:
    """The [security] keys of member `member`'s daemon for identities issued into `out`."""
    out = Path(out)
    return {"identity_file": str(identity_path(out, member, role)), "roster_file": str(out / "roster.json"),
            "authority_file": str(out / "authority.pub")}
