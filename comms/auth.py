"""Authentication of frames: HMAC-SHA256 under keys that bind roles, and replay protection.

Keys: the ground station holds the fleet master key; everything else is derived from it
with HKDF-SHA256 (RFC 5869): the fleet key (`fleet_key`) signs what every member may say
to everyone (vehicle states, unit beacons), and each vehicle's order key
(`order_key(master, vehicle_id)`) signs the orders to that vehicle and its answers. A rover
holds the fleet key and its own order key only, so a captured rover can neither move
another vehicle nor derive its key.

Every frame (layout in `comms.codec`) carries its sender id, a sequence number and a
millisecond timestamp in the header, and ends with `TAG_SIZE` = 12 bytes of
HMAC-SHA256(fleet key, header ‖ body). 96 bits keep a blind forgery at odds of 2⁻⁹⁶ per try
while leaving room in a 66-byte XBee frame (NIST SP 800-107 allows truncation to ≥ 64 bits).

Freshness: a frame is accepted only when its timestamp is within `window_ms` (default 30 s)
of the receiver's clock, so fleet clocks must agree to well within that (GNSS time or NTP).
Inside the window, each (timestamp, sequence) pair of a sender is accepted once; together
with the window this rejects every replay without needing senders to persist counters
across restarts. The remembered pairs per sender are capped; when the cap evicts a pair,
every frame not newer than it is treated as a replay, so eviction never reopens a hole.
The window's old edge follows the newest time the receiver has ever seen (its clock's
high-water mark), not the clock itself, so a receiver whose clock steps back does not
reopen the window for frames it already forgot. With a `ReplayStore` the high-water mark
and the remembered pairs survive a restart (a file in the daemon's state directory,
replaced atomically after every accepted frame).

`Verifier.decode` never raises: it returns a `comms.codec.Frame` or a `comms.codec.Rejection`
(truncated, oversize, wrong version, bad tag, bad bytes, stale, replay) and counts it.

Complexity: O(frame length) per frame; memory O(senders · max_remembered).
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import json
import logging
import os
import stat
import time
from collections.abc import Callable
from pathlib import Path

from comms import codec
from comms.codec import FORMAT_VERSION, HEADER_SIZE, MAX_FRAME, TAG_SIZE, Frame, RejectReason, Rejection
from comms.messages import Message
from planning.errors import SightlinkError
from planning.inputs import loads_json, read_text

log = logging.getLogger(__name__)

#: shortest fleet key accepted, bytes
MIN_KEY_BYTES = 16


def now_ms() -> int:
    return time.time_ns() // 1_000_000


def tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()[:TAG_SIZE]


def check_key(key: bytes) -> bytes:
    if len(key) < MIN_KEY_BYTES:
        raise SightlinkError(f"the fleet key must be at least {MIN_KEY_BYTES} bytes, got {len(key)}")
    return bytes(key)


def parse_key(text: str, source: str = "fleet key") -> bytes:
    """A fleet key written as hex (whitespace ignored)."""
    try:
        key = bytes.fromhex("".join(text.split()))
    except ValueError:
        raise SightlinkError(f"{source}: expected the fleet key as hexadecimal digits") from None
    try:
        return check_key(key)
    except SightlinkError as exc:
        raise SightlinkError(f"{source}: {exc}") from None


#: largest key file read (a hex key with comments fits easily)
MAX_KEY_FILE = 4096


def load_key(path: str | os.PathLike, what: str = "key file") -> bytes:
    """Read a hex key file (e.g. made by `openssl rand -hex 32 > fleet.key`).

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


def write_key(path: str | os.PathLike, key: bytes) -> None:
    """Write a key as hex to a new file of mode 0600 (never over an existing file)."""
    fd = os.open(os.fspath(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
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
    """The key every fleet member holds: states and beacons."""
    return hkdf(check_key(master), b"fleet")


def order_key(master: bytes, vehicle_id: int) -> bytes:
    """The key only the ground station and vehicle `vehicle_id` hold: its orders and answers."""
    if not 0 <= vehicle_id <= 0xFFFF:
        raise SightlinkError(f"vehicle id must be in 0..65535, got {vehicle_id}")
    return hkdf(check_key(master), b"order:%d" % vehicle_id)


class Signer:
    """Seals messages from one sender: header fields, then the tag.

    The sequence number counts frames from this signer (wrapping at 2³²); the timestamp
    comes from `clock` (ms since the epoch).
    """

    def __init__(self, key: bytes, sender: int, clock: Callable[[], int] = now_ms) -> None:
        self._key = check_key(key)
        self.sender = sender
        self._clock = clock
        self._seq = 0

    def seal(self, message: Message, timestamp_ms: int | None = None) -> bytes:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        ts = self._clock() if timestamp_ms is None else timestamp_ms
        frame = codec.encode(message, self.sender, self._seq, ts)
        return frame + tag(self._key, frame)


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
                                 f"remove it only if the fleet key is also replaced") from None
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
    """Checks frames and remembers what it accepted.

    `key` is one key for every sender, or a function from the sender id to its key (None:
    nobody with that id may speak here, dropped as BAD_TAG). `counts` tallies rejections by
    reason; `accepted` counts frames let through. With `store`, the memory survives restarts:
    saved after every accepted frame, or with `autosave` False only when `save()` is called
    (a daemon saves before it acts on what it accepted, off its event loop).
    """

    def __init__(self, key: bytes | Callable[[int], bytes | None], window_ms: int = 30_000,
                 max_remembered: int = 4096, clock: Callable[[], int] = now_ms,
                 store: ReplayStore | None = None, autosave: bool = True) -> None:
        self.autosave = autosave
        if callable(key):
            self._key_for = key
        else:
            fixed = check_key(key)
            self._key_for = lambda sender: fixed
        self.window_ms = window_ms
        self.max_remembered = max_remembered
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
        """The authenticated frame in `data`, or the counted reason it was dropped. Never raises."""
        try:
            result = self._decode(bytes(data), self._clock() if now is None else now)
        except Exception as exc:  # noqa: BLE001 - never raise on network input
            log.debug("frame check failed", exc_info=True)
            result = Rejection(RejectReason.BAD_BYTES, f"{type(exc).__name__}: {exc}")
        if isinstance(result, Rejection):
            self.counts[result.reason] += 1
            log.debug("dropped frame: %s %s", result.reason.value, result.detail)
        else:
            self.accepted += 1
        return result

    def _decode(self, data: bytes, now: int) -> Frame | Rejection:
        if len(data) < HEADER_SIZE + TAG_SIZE:
            return Rejection(RejectReason.TRUNCATED, f"{len(data)} bytes")
        if len(data) > MAX_FRAME:
            return Rejection(RejectReason.OVERSIZE, f"{len(data)} bytes, at most {MAX_FRAME}")
        if data[0] != FORMAT_VERSION:
            return Rejection(RejectReason.WRONG_VERSION, f"version {data[0]}")
        body, mac = data[:-TAG_SIZE], data[-TAG_SIZE:]
        key = self._key_for(int.from_bytes(data[2:4], "little"))
        if key is None or not hmac.compare_digest(mac, tag(key, body)):
            return Rejection(RejectReason.BAD_TAG, "tag does not match the key")
        frame = codec.decode(body)
        if isinstance(frame, Rejection):
            return frame
        high = max(self._high, now)
        if frame.timestamp_ms > now + self.window_ms or frame.timestamp_ms < high - self.window_ms:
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
