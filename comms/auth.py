"""Authentication of frames: HMAC-SHA256 under the fleet key, and replay protection.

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

`Verifier.decode` never raises: it returns a `comms.codec.Frame` or a `comms.codec.Rejection`
(truncated, oversize, wrong version, bad tag, bad bytes, stale, replay) and counts it.

Complexity: O(frame length) per frame; memory O(senders · max_remembered).
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

from comms import codec
from comms.codec import FORMAT_VERSION, HEADER_SIZE, MAX_FRAME, TAG_SIZE, Frame, RejectReason, Rejection
from comms.messages import Message
from planning.errors import SightlinkError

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


def load_key(path: str | os.PathLike) -> bytes:
    """Read a hex fleet key file (e.g. made by `openssl rand -hex 32 > fleet.key`)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SightlinkError(f"cannot read the fleet key file {p}: {exc.strerror}") from None
    if p.stat().st_mode & 0o077:
        log.warning("fleet key file %s is readable by others; chmod 600 it", p)
    return parse_key(text, str(p))


def generate_key() -> bytes:
    return os.urandom(32)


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


class Verifier:
    """Checks frames from any fleet member and remembers what it accepted.

    `counts` tallies rejections by reason; `accepted` counts frames let through.
    """

    def __init__(self, key: bytes, window_ms: int = 30_000, max_remembered: int = 4096,
                 clock: Callable[[], int] = now_ms) -> None:
        self._key = check_key(key)
        self.window_ms = window_ms
        self.max_remembered = max_remembered
        self._clock = clock
        # per sender: (timestamp, seq) pairs accepted inside the window, oldest first,
        # and the newest pair ever evicted (anything not newer is a replay)
        self._seen: dict[int, collections.OrderedDict[tuple[int, int], None]] = {}
        self._floor: dict[int, tuple[int, int]] = {}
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
        if not hmac.compare_digest(mac, tag(self._key, body)):
            return Rejection(RejectReason.BAD_TAG, "tag does not match the fleet key")
        frame = codec.decode(body)
        if isinstance(frame, Rejection):
            return frame
        if abs(now - frame.timestamp_ms) > self.window_ms:
            return Rejection(RejectReason.STALE, f"timestamp {frame.timestamp_ms - now:+d} ms from now")
        stamp = (frame.timestamp_ms, frame.seq)
        seen = self._seen.setdefault(frame.sender, collections.OrderedDict())
        floor = self._floor.get(frame.sender)
        if stamp in seen or floor is not None and stamp <= floor:
            return Rejection(RejectReason.REPLAY, f"sender {frame.sender} seq {frame.seq}")
        seen[stamp] = None
        self._prune(frame.sender, seen, now)
        return frame

    def _prune(self, sender: int, seen: collections.OrderedDict, now: int) -> None:
        # pairs older than the window are covered by the staleness check; forget them
        while seen and next(iter(seen))[0] < now - self.window_ms:
            seen.popitem(last=False)
        while len(seen) > self.max_remembered:
            stamp, _ = seen.popitem(last=False)
            self._floor[sender] = max(self._floor.get(sender, stamp), stamp)
