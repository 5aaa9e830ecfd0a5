"""`comms.transport.Transport` over XBee 3 radios (DigiMesh firmware, API mode, 64-bit addresses).

Problem: carry the fleet's signed frames (`comms.codec`, at most `MAX_FRAME` = 118 bytes with
the Ed25519 signature) over a radio whose packets hold a few dozen bytes, where every byte costs air time,
and where the serial port may go away (a USB module unplugged) and come back.

Publish goes out as a DigiMesh broadcast; a request is unicast to the module of the vehicle
or unit its key names (its address learned from that member's own broadcasts, or given in
the configuration; broadcast while unknown), answered by unicast replies. The module reports
each transmission in a transmit status (0x8B): a failed unicast is retried, and a request that
gets no reply in its share of the timeout is sent again, up to `XBeeConfig.retries` times. A
responder remembers what it answered to each (requester, token, payload), so a repeated request
gets the same replies without running the handler twice (a signed frame must not reach the
handler twice: its verifier would take the copy for a replay).

Air header: keys never travel as strings. Every radio payload is

    offset size field
    0      1    role << 5 | kind      kind: KEY_KINDS below (5 bits, 1..31); role: `Role`
    1      2    id, little-endian     the vehicle or unit id in the key; 0xFFFF = "*" (requests)
    3      1    token                 requests and replies only: matches replies to requests
    3 or 4 n    payload               the signed frame, unchanged

so a key costs 3 bytes (publish) or 4 (request/reply). The fleet name is not sent: one radio
network (its ID and channel) carries one fleet, and a frame of another fleet fails its tag.

    kind  key (under sightlink/@v1/<fleet>/)   sent as
    1     vehicle/<id>/state                   broadcast by the vehicle
    2     vehicle/<id>/order                   request to the vehicle, unicast replies
    3     vehicle/<id>/progress                broadcast by the vehicle
    4     unit/<id>/beacon                     broadcast by the unit
    5     vehicle/<id>/validity                addressed: unicast to vehicle <id> (broadcast
                                         while its address is unknown); <id> is the receiver
    6     vehicle/<id>/validity_report         broadcast by the vehicle
    7     vehicle/<id>/auction_news            broadcast by the auctioneer
    8     gs/<id>/status                       request to ground-station service <id> (its
                                         JSON reply fits a radio frame only for a tiny fleet)
    9     vehicle/<id>/auction                 addressed, like 5: bids and answers to vehicle <id>
    10    vehicle/<id>/relay                   broadcast by vehicle <id>: a frame it heard and passes
                                         on (a unit's beacon, an auction frame)

A new key of `comms.transport.FleetKeys` needs one line in `KEY_KINDS`. The largest radio
payload is `MAX_AIR_PAYLOAD` = MAX_FRAME + 4 = 122 bytes, more than any XBee 3 carries in one
packet (NP: DigiMesh 73, 66 with EE=1; 802.15.4 up to 100). At open the transport reads the
module's NP and, on every send, splits a radio payload larger than NP into fragments:

    offset size field
    0      1    7 << 5 | message number (5 bits, per sender, wrapping)
    1      1    index << 4 | count        (count 2..15 fragments)
    2      n    the next NP - 2 bytes of the radio payload

Fragments go out back to back (one payload's at a time) to the same destination; a unicast is acknowledged
per fragment by the module, and a failed fragment fails the whole payload (the layer above
retries as before). The receiver puts a payload back together (`Fragments`) only when every
fragment of one (sender, message number) has arrived within `FRAGMENT_TIMEOUT_S`; it keeps
at most `FRAGMENT_PENDING` incomplete payloads per sender and `FRAGMENT_PENDING_ALL` in all
(the oldest dropped first, counted), so a sender's flood of first fragments costs bounded
memory and only that sender's incomplete payloads. Fragmentation costs air time: the 39
bytes of overhead per packet are paid per fragment (`benchmarks/bench_xbee.py` measures it).
A module whose NP is below `MIN_NP` (the 15 fragments of a largest payload) is refused.

Air time is accounted as (AIR_OVERHEAD_BYTES + payload) · 8 / bitrate per attempt, plus an
acknowledgement of ACK_AIR_BYTES per unicast attempt: 802.15.4 PHY (6 bytes), MAC header with
64-bit addresses and FCS (23), DigiMesh network header (≈ 10). This is an accounting model, not
a PHY simulation (no CSMA back-off, no turnaround); the emulator `sim.radio` uses the same.
The attempts are those the transmit status reports; a frame the module refused (resource error,
too large) took none.

Callbacks and handlers run in the asyncio loop that opened the transport; digi-xbee's reader
thread only hands packets over with `call_soon_threadsafe`. Complexity: O(payload) per frame;
memory O(window + remembered replies + known addresses).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import enum
import hashlib
import logging
import math
import os
import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from digi.xbee.devices import DigiMeshDevice
from digi.xbee.exception import ATCommandException, TimeoutException
from digi.xbee.models.address import XBee16BitAddress, XBee64BitAddress
from digi.xbee.packets.common import ReceivePacket, TransmitPacket, TransmitStatusPacket

from comms.clock import wait_event
from comms.codec import MAX_FRAME
from comms.daemonconfig import interval
from comms.transport import Callback, Closeable, FleetKeys, Handler, Reply, Transport, TransportError
from planning.errors import SightlinkError

log = logging.getLogger(__name__)

#: (entity, leaf) of a fleet key → air kind (1..31)
KEY_KINDS: dict[tuple[str, str], int] = {
    ("vehicle", "state"): 1,
    ("vehicle", "order"): 2,
    ("vehicle", "progress"): 3,
    ("unit", "beacon"): 4,
    ("vehicle", "validity"): 5,
    ("vehicle", "validity_report"): 6,
    ("vehicle", "auction_news"): 7,
    ("gs", "status"): 8,
    ("vehicle", "auction"): 9,
    ("vehicle", "relay"): 10,
}
#: kinds whose id names the receiver, not the publisher: sent unicast, never learned from
ADDRESSED_KINDS = frozenset({5, 9})
_KIND_KEYS = {code: name for name, code in KEY_KINDS.items()}

WILDCARD_ID = 0xFFFF
PUBLISH_HEADER = struct.Struct("<BH")
REQUEST_HEADER = struct.Struct("<BHB")
MAX_AIR_PAYLOAD = MAX_FRAME + REQUEST_HEADER.size  # 122
#: first-byte role of a fragment (Role uses 0..6)
FRAGMENT_ROLE = 7
FRAGMENT_HEADER = 2
MAX_FRAGMENTS = 15
#: smallest NP that carries a largest payload in MAX_FRAGMENTS fragments
MIN_NP = FRAGMENT_HEADER + -(-MAX_AIR_PAYLOAD // MAX_FRAGMENTS)
#: an incomplete payload is forgotten this long after its first fragment, s
FRAGMENT_TIMEOUT_S = 2.0
#: incomplete payloads kept per sender, and in all
FRAGMENT_PENDING = 4
FRAGMENT_PENDING_ALL = 64
BROADCAST_ADDRESS = bytes.fromhex("000000000000FFFF")

#: bytes on air around every RF payload: PHY 6 + MAC (64-bit addresses, FCS) 23 + DigiMesh ≈ 10
AIR_OVERHEAD_BYTES = 39
#: bytes on air of the acknowledgement of one unicast attempt (5-byte MAC ack + PHY)
ACK_AIR_BYTES = 11
DEFAULT_BITRATE = 250_000

#: transmit status codes (0x8B delivery status) this module names in logs and counts
TX_SUCCESS = 0x00
TX_NETWORK_ACK_FAILURE = 0x21
TX_ROUTE_NOT_FOUND = 0x25
TX_RESOURCE_ERROR = 0x32
TX_PAYLOAD_TOO_LARGE = 0x74
#: statuses of a frame that never went on air (CCA failure, no buffers, resource error, too large)
_NOT_ON_AIR = frozenset({0x02, 0x18, TX_RESOURCE_ERROR, TX_PAYLOAD_TOO_LARGE})


class Role(enum.IntEnum):
    """What an air frame is (3 bits). A *_LAST reply is the responder's final one; END says
    that the responder has nothing (more) to send, e.g. its handler returned None."""

    PUBLISH = 0
    REQUEST = 1
    REPLY = 2
    REPLY_ERROR = 3
    REPLY_LAST = 4
    REPLY_ERROR_LAST = 5
    END = 6


def air_time(payload_len: int, bitrate: int = DEFAULT_BITRATE, unicast: bool = False, attempts: int = 1) -> float:
    """Seconds on air for `attempts` transmissions of an RF payload of `payload_len` bytes."""
    per = AIR_OVERHEAD_BYTES + payload_len + (ACK_AIR_BYTES if unicast else 0)
    return attempts * per * 8.0 / bitrate


@dataclass(frozen=True)
class AirFrame:
    """One decoded radio payload."""

    role: Role
    kind: int
    id: int
    token: int | None
    payload: bytes


def encode_air(role: Role, kind: int, ident: int, payload: bytes, token: int = 0) -> bytes:
    first = (int(role) << 5) | kind
    if role == Role.PUBLISH:
        return PUBLISH_HEADER.pack(first, ident) + payload
    return REQUEST_HEADER.pack(first, ident, token) + payload


def decode_air(data: bytes) -> AirFrame | None:
    """The air frame in `data`, or None for bytes that are not one (never raises)."""
    if len(data) < PUBLISH_HEADER.size:
        return None
    first, ident = PUBLISH_HEADER.unpack_from(data)
    role_code, kind = first >> 5, first & 0x1F
    if role_code not in Role._value2member_map_ or kind not in _KIND_KEYS:
        return None
    role = Role(role_code)
    if role == Role.PUBLISH:
        return AirFrame(role, kind, ident, None, bytes(data[PUBLISH_HEADER.size:])) if ident != WILDCARD_ID else None
    if len(data) < REQUEST_HEADER.size:
        return None
    return AirFrame(role, kind, ident, data[3], bytes(data[REQUEST_HEADER.size:]))


def fragment(data: bytes, np_: int, number: int) -> list[bytes]:
    """`data` as the radio payloads that carry it under a maximum payload of `np_` bytes:
    itself when it fits, else numbered fragments (see the module docstring)."""
    if len(data) <= np_:
        return [data]
    room = np_ - FRAGMENT_HEADER
    count = -(-len(data) // room) if room > 0 else MAX_FRAGMENTS + 1
    if count > MAX_FRAGMENTS:
        raise TransportError(f"{len(data)} bytes need {count} fragments at NP {np_}, at most {MAX_FRAGMENTS}")
    first = (FRAGMENT_ROLE << 5) | (number & 0x1F)
    return [bytes([first, (i << 4) | count]) + data[i * room:(i + 1) * room] for i in range(count)]


class Fragments:
    """Puts fragmented radio payloads back together, in bounded memory (module docstring)."""

    def __init__(self, timeout_s: float = FRAGMENT_TIMEOUT_S, per_sender: int = FRAGMENT_PENDING,
                 in_all: int = FRAGMENT_PENDING_ALL) -> None:
        self.timeout_s, self.per_sender, self.in_all = timeout_s, per_sender, in_all
        self._pending: collections.OrderedDict[tuple[bytes, int], tuple[float, int, dict[int, bytes]]] = \
            collections.OrderedDict()
        self.dropped = 0  # incomplete payloads given up (timeout, memory bound, inconsistent fragment)

    @staticmethod
    def is_fragment(data: bytes) -> bool:
        return len(data) >= 1 and data[0] >> 5 == FRAGMENT_ROLE

    def add(self, source: bytes, data: bytes, now: float) -> bytes | None:
        """The whole payload once `data` completes it, else None."""
        self._expire(now)
        if len(data) <= FRAGMENT_HEADER:
            self.dropped += 1
            return None
        number, index, count = data[0] & 0x1F, data[1] >> 4, data[1] & 0x0F
        if not 2 <= count <= MAX_FRAGMENTS or index >= count:
            self.dropped += 1
            return None
        key = (source, number)
        entry = self._pending.get(key)
        if entry is not None and entry[1] != count:
            del self._pending[key]  # a new payload under a reused number: start again
            self.dropped += 1
            entry = None
        if entry is None:
            mine = [k for k in self._pending if k[0] == source]
            while len(mine) >= self.per_sender:
                del self._pending[mine.pop(0)]
                self.dropped += 1
            while len(self._pending) >= self.in_all:
                self._pending.popitem(last=False)
                self.dropped += 1
            entry = self._pending[key] = (now, count, {})
        entry[2][index] = bytes(data[FRAGMENT_HEADER:])
        if len(entry[2]) < count:
            return None
        del self._pending[key]
        return b"".join(entry[2][i] for i in range(count))

    def _expire(self, now: float) -> None:
        while self._pending and next(iter(self._pending.values()))[0] < now - self.timeout_s:
            self._pending.popitem(last=False)
            self.dropped += 1


def key_of(keys: FleetKeys, kind: int, ident: int) -> str:
    entity, leaf = _KIND_KEYS[kind]
    return f"{keys.prefix}/{entity}/{'*' if ident == WILDCARD_ID else ident}/{leaf}"


def parse_key(keys: FleetKeys, key: str, wildcard: bool = False) -> tuple[int, int]:
    """(kind, id) of a fleet key; TransportError for a key the radio cannot carry."""
    head = keys.prefix + "/"
    parts = key[len(head):].split("/") if key.startswith(head) else []
    if len(parts) != 3:
        raise TransportError(f"the XBee transport carries only the fleet's keys ({head}<entity>/<id>/<leaf>), "
                             f"not {key!r}")
    if (parts[0], parts[2]) not in KEY_KINDS:
        raise TransportError(f"the XBee transport carries only the fleet's keys: {key!r} has no air kind "
                             f"(add ({parts[0]!r}, {parts[2]!r}) to comms.xbee_transport.KEY_KINDS)")
    entity, ident, leaf = parts
    if ident == "*" and wildcard:
        return KEY_KINDS[(entity, leaf)], WILDCARD_ID
    if not ident.isdigit() or int(ident) >= WILDCARD_ID:
        raise TransportError(f"{key!r}: the id must be a decimal number below {WILDCARD_ID}")
    return KEY_KINDS[(entity, leaf)], int(ident)


def key_intersects(a: str, b: str) -> bool:
    """True when the Zenoh-style key expressions `a` and `b` (chunks, `*`, `**`) share a key."""
    return _chunks_meet(tuple(a.split("/")), tuple(b.split("/")))


def _chunks_meet(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        return all(chunk == "**" for chunk in a + b)
    if a[0] == "**":
        return _chunks_meet(a[1:], b) or _chunks_meet(a, b[1:])
    if b[0] == "**":
        return _chunks_meet(a, b[1:]) or _chunks_meet(a[1:], b)
    if a[0] != b[0] and "*" not in (a[0], b[0]):
        return False
    return _chunks_meet(a[1:], b[1:])


# ------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class XBeeConfig:
    """How a daemon reaches its XBee module (the `[xbee]` table of its configuration).

    port         serial device of the module; prefer a name that survives re-plugging,
                 e.g. /dev/serial/by-id/usb-FTDI_...  (required)
    baud         serial speed; the module's BD must match (BD=7 for 115200)
    check_np     refuse, at open, a module whose NP is below MIN_NP (11 bytes); false
                 opens it anyway and drops (and counts) every frame that does not fit
    network_id   if set, refuse a module whose DigiMesh network ID (ID) differs
    retries      retransmissions of a request (after a failed transmit status or no reply
                 within its share of the timeout) and of a reply (after a failed status)
    tx_timeout_s longest wait for the module's transmit status of one frame
    at_timeout_s longest wait for the module's answer to one AT query (at open)
    reopen_s     pause between attempts to reopen the port after it went away
    window       transmit requests in flight at once (the module's buffer is small)
    bitrate      RF data rate for the air-time account, bit/s (XBee 3 at 2.4 GHz: 250000)
    addresses    fixed 64-bit addresses, {"vehicle/3": "0013A20041000003", ...}; members not
                 listed are learned from their broadcasts
    """

    port: str
    baud: int = 115200
    check_np: bool = True
    network_id: int | None = None
    retries: int = 2
    tx_timeout_s: float = 2.0
    at_timeout_s: float = 1.0
    reopen_s: float = 1.0
    window: int = 8
    bitrate: int = DEFAULT_BITRATE
    addresses: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port:
            raise SightlinkError("xbee.port: the serial device of the module is required")
        _whole(self.baud, "baud", 1200, 921_600)
        _whole(self.retries, "retries", 0, 20)
        _whole(self.window, "window", 1, 64)
        _whole(self.bitrate, "bitrate", 1000, 10_000_000)
        if self.network_id is not None:
            _whole(self.network_id, "network_id", 0, 0xFFFF)
        for name, longest in (("tx_timeout_s", 60.0), ("at_timeout_s", 60.0), ("reopen_s", 3600.0)):
            interval(getattr(self, name), f"xbee.{name}", lambda key, message: SightlinkError(f"{key}: {message}"),
                     hi=longest)
        if not isinstance(self.check_np, bool):
            raise SightlinkError(f"xbee.check_np: must be true or false, got {self.check_np!r}")
        book = {}
        for member, address in dict(self.addresses).items():
            entity, _, ident = str(member).partition("/")
            if entity not in ("vehicle", "unit") or not ident.isdigit() or int(ident) >= WILDCARD_ID:
                raise SightlinkError(f"xbee.addresses: {member!r} must be 'vehicle/<id>' or 'unit/<id>'")
            try:
                raw = bytes.fromhex(str(address))
            except ValueError:
                raw = b""
            if len(raw) != 8:
                raise SightlinkError(f"xbee.addresses.{member}: expected 16 hex digits, got {address!r}")
            book[(entity, int(ident))] = raw
        object.__setattr__(self, "_book", book)

    @property
    def address_book(self) -> dict[tuple[str, int], bytes]:
        return dict(self._book)  # type: ignore[attr-defined]

    @classmethod
    def from_table(cls, table: Mapping[str, Any], source: str = "xbee") -> "XBeeConfig":
        """An XBeeConfig from a parsed TOML table; unknown keys and bad values raise
        SightlinkError("<source>: xbee.<key>: ...")."""
        known = {f.name for f in dataclasses.fields(cls)}
        for key in table:
            if key not in known:
                raise SightlinkError(f"{source}: xbee.{key}: unknown key (known: {', '.join(sorted(known))})")
        if "port" not in table:
            raise SightlinkError(f"{source}: xbee.port: missing (required)")
        try:
            return cls(**dict(table))
        except SightlinkError as exc:
            raise SightlinkError(f"{source}: {exc}") from None
        except TypeError as exc:
            raise SightlinkError(f"{source}: xbee: {exc}") from None


def _whole(value: Any, name: str, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise SightlinkError(f"xbee.{name}: must be a whole number in {lo}..{hi}, got {value!r}")


@dataclass(frozen=True)
class ModuleSettings:
    """What the module reported at open (None: the module did not answer that AT query)."""

    address: str
    node_id: str
    hardware: int
    firmware: str
    np: int
    network_id: int | None
    channel: int | None
    encryption: int | None
    hops: int | None


class ModuleRefused(TransportError):
    """The module answered but is not fit for the fleet (NP too small, another network)."""


@dataclass
class XBeeStats:
    """Counters since the transport was created (a snapshot via `XBeeTransport.stats`)."""

    sent: int = 0  # frames handed to the module (every attempt)
    received: int = 0  # air frames delivered to a callback, handler or request
    tx_failures: int = 0  # transmit status other than success, or none in time
    retries: int = 0  # retransmissions of requests and replies
    dropped_rx: int = 0  # received bytes that were no air frame, or of no interest
    dropped_tx: int = 0  # frames not sent: too large, module down
    fragments_sent: int = 0  # radio packets that carried a fragment (every attempt)
    reassembled: int = 0  # payloads put back together from fragments
    fragments_dropped: int = 0  # incomplete payloads given up (timeout, memory bound)
    duplicates: int = 0  # repeated requests answered from memory, repeated replies
    reopens: int = 0
    air_time_s: float = 0.0
    statuses: dict[int, int] = field(default_factory=dict)  # transmit status code -> count


# ------------------------------------------------------------------ the transport


class _Subscription(Closeable):
    def __init__(self, registry: list, entry) -> None:
        self._registry, self._entry = registry, entry

    def close(self) -> None:
        if self._entry in self._registry:
            self._registry.remove(self._entry)


@dataclass
class _Outstanding:
    gather: bool  # a wildcard request: replies from anyone until the timeout
    member: tuple[str, int]
    replies: list[Reply] = field(default_factory=list)
    seen: set = field(default_factory=set)
    done: asyncio.Event = field(default_factory=asyncio.Event)


class _Down(Exception):
    pass


class _ReaderNoise(logging.Filter):
    """digi-xbee's reader loops on a vanished port with one warning per read; the transport
    notices the port is gone by itself, so the flood is kept out of the logs."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "readiness to read but returned no data" not in record.getMessage()


logging.getLogger("digi.xbee.reader").addFilter(_ReaderNoise())

#: replies a responder remembers per (requester, token, payload), and for how long
_REMEMBER = 256
_REMEMBER_S = 30.0
#: pause before retrying a request whose transmission failed (times the attempt number)
_RETRY_PAUSE_S = 0.02
#: transmit statuses missed in a row after which the module is taken for gone and reopened
_SILENT_LIMIT = 3
#: a module heard within this many seconds counts as reachable (`connected`)
HEARD_S = 5.0


class XBeeTransport(Transport):
    """One XBee module on a serial port, bound to the running asyncio loop and one fleet.

    `device_factory(port, baud, timeout)` makes the digi-xbee device (default DigiMeshDevice).
    """

    def __init__(self, config: XBeeConfig, fleet: str | FleetKeys,
                 device_factory: Callable[[str, int, float], Any] | None = None) -> None:
        self.config = config
        self.keys = fleet if isinstance(fleet, FleetKeys) else FleetKeys(fleet)
        self._factory = device_factory or _digimesh
        self._loop: asyncio.AbstractEventLoop | None = None
        self._device = None
        self._generation = 0
        self._rdev: int | None = None
        self._settings: ModuleSettings | None = None
        self._pending: dict[int, asyncio.Future] = {}
        self._window: asyncio.Semaphore | None = None
        self._subs: list[tuple[str, Callback]] = []
        self._handlers: list[tuple[str, Handler]] = []
        self._requests: dict[int, _Outstanding] = {}
        self._token = 0
        self._answered: collections.OrderedDict[tuple, tuple[float, list[bytes] | None]] = collections.OrderedDict()
        self._book = config.address_book
        self._static = set(self._book)
        self._heard = -math.inf
        self._supervisor: asyncio.Task | None = None
        self._tasks: set[asyncio.Task] = set()
        self._closing = False
        self._stats = XBeeStats()
        self._writer: concurrent.futures.ThreadPoolExecutor | None = None
        self._silent = 0  # transmit statuses missed in a row
        self._fragments = Fragments()
        self._message_number = 0
        self._fragmenting: asyncio.Lock | None = None

    # -------------------------------------------------------------- life cycle

    async def open(self) -> None:
        """Open the module; raises ModuleRefused for an unfit one. A port that is absent or
        silent is not an error: the transport keeps trying every `reopen_s` (connected() False)."""
        self._loop = asyncio.get_running_loop()
        self._window = asyncio.Semaphore(self.config.window)
        self._fragmenting = asyncio.Lock()
        self._writer = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="xbee-write")
        self._closing = False
        try:
            await self._attach()
        except ModuleRefused:
            raise
        except TransportError as exc:
            log.warning("%s; retrying every %g s", exc, self.config.reopen_s)
        self._supervisor = self._loop.create_task(self._supervise())

    async def close(self) -> None:
        self._closing = True
        if self._supervisor is not None:
            self._supervisor.cancel()
            await asyncio.gather(self._supervisor, return_exceptions=True)
            self._supervisor = None
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await self._detach()
        for outstanding in self._requests.values():
            outstanding.done.set()
        if self._writer is not None:
            self._writer.shutdown(wait=False)

    @property
    def settings(self) -> ModuleSettings | None:
        """The module's settings as read at the last open (None while it is down)."""
        return self._settings

    def module_up(self) -> bool:
        """The module is open and its port is there (the rover's Link.XBEE)."""
        return self._device is not None

    def connected(self) -> bool:
        return self._device is not None and time.monotonic() - self._heard < HEARD_S

    def stats(self) -> XBeeStats:
        snapshot = dataclasses.replace(self._stats)
        snapshot.statuses = dict(self._stats.statuses)
        return snapshot

    async def _attach(self) -> None:
        generation = self._generation + 1
        device, settings, rdev = await asyncio.to_thread(self._open_device, generation)
        self._device, self._settings, self._rdev, self._generation = device, settings, rdev, generation
        self._silent = 0
        log.info("xbee %s on %s: NP %d, network %s, channel %s", settings.address, self.config.port,
                 settings.np, _hex(settings.network_id), _hex(settings.channel))

    def _open_device(self, generation: int):
        cfg = self.config
        try:
            rdev = os.stat(cfg.port).st_rdev
        except OSError as exc:
            raise TransportError(f"xbee port {cfg.port}: {exc.strerror}") from None
        device = self._factory(cfg.port, cfg.baud, cfg.at_timeout_s)
        try:
            device.open()
            settings = _read_settings(device)
            if cfg.check_np and settings.np < MIN_NP:
                raise ModuleRefused(f"xbee {settings.address} on {cfg.port}: NP is {settings.np} bytes but "
                                    f"fragments need at least {MIN_NP} (or set xbee.check_np = false)")
            if cfg.network_id is not None and settings.network_id != cfg.network_id:
                raise ModuleRefused(f"xbee {settings.address} on {cfg.port}: network ID {_hex(settings.network_id)}, "
                                    f"configured {_hex(cfg.network_id)}")
            device.add_packet_received_callback(lambda packet: self._from_reader(generation, packet))
        except ModuleRefused:
            _close_quietly(device)
            raise
        except Exception as exc:  # noqa: BLE001 - digi-xbee and pyserial raise many kinds
            _close_quietly(device)
            raise TransportError(f"cannot open xbee on {cfg.port}: {type(exc).__name__}: {exc}") from None
        return device, settings, rdev

    async def _detach(self) -> None:
        device, self._device, self._settings = self._device, None, None
        self._generation += 1  # packets still queued from the old device are ignored
        for future in self._pending.values():
            if not future.done():
                future.set_result(None)
        self._pending.clear()
        if device is not None:
            await asyncio.to_thread(_close_quietly, device)

    async def _supervise(self) -> None:
        """Notice a vanished port (gone, replaced, reader stopped) and reopen it."""
        check = min(0.25, self.config.reopen_s)
        while not self._closing:
            if self._device is not None:
                await asyncio.sleep(check)
                if self._device is not None and not self._healthy():
                    log.warning("xbee port %s went away", self.config.port)
                    await self._detach()
                continue
            try:
                await self._attach()
                self._stats.reopens += 1
                log.info("xbee port %s reopened", self.config.port)
            except TransportError as exc:
                # a module that answers but is unfit is worth a warning each time; an absent one is not
                log.log(logging.WARNING if isinstance(exc, ModuleRefused) else logging.DEBUG, "%s", exc)
                await asyncio.sleep(self.config.reopen_s)

    def _healthy(self) -> bool:
        device = self._device
        try:
            same = os.stat(self.config.port).st_rdev == self._rdev
        except OSError:
            return False
        listener = getattr(device, "_packet_listener", None)
        running = listener is None or listener.is_running()
        return same and running and device.is_open() and device.comm_iface.is_interface_open

    # -------------------------------------------------------------- the reader thread's side

    def _from_reader(self, generation: int, packet) -> None:
        """Runs in digi-xbee's reader thread: copy plain values and hand them to the loop."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            if isinstance(packet, TransmitStatusPacket):
                item = (self._on_status, generation, packet.frame_id, packet.transmit_status.code,
                        packet.transmit_retry_count)
            elif isinstance(packet, ReceivePacket):
                item = (self._on_receive, generation, bytes(packet.x64bit_source_addr.address),
                        bytes(packet.rf_data or b""), packet.receive_options)
            else:
                return
            loop.call_soon_threadsafe(*item)
        except RuntimeError:  # loop closed between the check and the call
            pass

    def _on_status(self, generation: int, frame_id: int, status: int, mac_retries: int) -> None:
        future = self._pending.get(frame_id) if generation == self._generation else None
        if future is not None and not future.done():
            future.set_result((status, mac_retries))

    def _on_receive(self, generation: int, source: bytes, data: bytes, options: int) -> None:
        if generation != self._generation:
            return
        self._heard = time.monotonic()
        if Fragments.is_fragment(data):
            before = self._fragments.dropped
            whole = self._fragments.add(source, data, self._heard)
            self._stats.fragments_dropped += self._fragments.dropped - before
            if whole is None:
                return
            self._stats.reassembled += 1
            data = whole
        frame = decode_air(data)
        if frame is None:
            self._stats.dropped_rx += 1
            log.debug("dropped %d radio bytes from %s: not an air frame", len(data), source.hex())
            return
        key = key_of(self.keys, frame.kind, frame.id)
        if frame.role == Role.PUBLISH:
            member = (_KIND_KEYS[frame.kind][0], frame.id)
            if member not in self._static and frame.kind not in ADDRESSED_KINDS:
                self._book[member] = source  # members publish under their own id
            self._deliver(key, frame.payload)
        elif frame.role == Role.REQUEST:
            self._spawn(self._answer(source, frame, key, broadcast=bool(options & 0x02)))
        else:
            self._collect(source, frame)

    def _deliver(self, key: str, payload: bytes) -> None:
        matched = False
        for expr, callback in list(self._subs):
            if key_intersects(expr, key):
                matched = True
                try:
                    callback(key, payload)
                except Exception:  # noqa: BLE001 - one subscriber's bug must not stop the others
                    log.exception("subscriber of %s failed", expr)
        if matched:
            self._stats.received += 1
        else:
            self._stats.dropped_rx += 1

    def _collect(self, source: bytes, frame: AirFrame) -> None:
        outstanding = self._requests.get(frame.token)
        if outstanding is None:
            self._stats.dropped_rx += 1  # a reply after its request ended
            return
        if frame.role != Role.END:
            identity = (source, frame.role in (Role.REPLY, Role.REPLY_LAST), frame.payload)
            if identity in outstanding.seen:
                self._stats.duplicates += 1
            else:
                outstanding.seen.add(identity)
                outstanding.replies.append(Reply(frame.payload, identity[1]))
                self._stats.received += 1
        if frame.role in (Role.REPLY_LAST, Role.REPLY_ERROR_LAST, Role.END) and not outstanding.gather:
            if outstanding.member not in self._static and frame.role != Role.END:
                self._book[outstanding.member] = source  # the member answered from here
            outstanding.done.set()

    # -------------------------------------------------------------- sending

    async def _transmit(self, destination: bytes, data: bytes, wait: bool = True) -> int | None:
        """Hand one radio payload to the module, in fragments when it exceeds NP; the transmit
        status (the first that is not a success, for fragments), or None if none came in time.
        With `wait` False, return once it is written (the statuses are counted as they come)."""
        settings = self._settings
        if self._device is None or settings is None:
            self._stats.dropped_tx += 1
            raise _Down(f"xbee module on {self.config.port} is down")
        if len(data) <= settings.np:
            return await self._transmit_packet(destination, data, wait)
        self._message_number = (self._message_number + 1) & 0x1F
        try:
            pieces = fragment(data, settings.np, self._message_number)
        except TransportError:
            self._stats.dropped_tx += 1
            raise
        # one payload's fragments go out back to back: a receiver never holds more than one
        # incomplete payload of a sender that is alive
        async with self._fragmenting:
            for piece in pieces:
                self._stats.fragments_sent += 1
                status = await self._transmit_packet(destination, piece, wait)
                if wait and status != TX_SUCCESS:
                    return status  # the rest would be of no use: the receiver cannot complete it
        return TX_SUCCESS if wait else None

    async def _transmit_packet(self, destination: bytes, data: bytes, wait: bool = True) -> int | None:
        """Hand one RF packet to the module; its transmit status, or None if none came in time.
        With `wait` False, return once the packet is written: its status is then taken in the
        background, the packet keeping its place in the window until then (the window bounds
        what is in flight either way)."""
        device = self._device
        settings = self._settings
        if device is None or settings is None:
            self._stats.dropped_tx += 1
            raise _Down(f"xbee module on {self.config.port} is down")
        if len(data) > settings.np:
            self._stats.dropped_tx += 1
            raise TransportError(f"{len(data)} bytes do not fit the module's NP of {settings.np}")
        window = self._window
        await window.acquire()
        try:
            frame_id = device.get_next_frame_id()
            while frame_id in self._pending:  # 255 ids; the window keeps far fewer in flight
                frame_id = device.get_next_frame_id()
            future = self._loop.create_future()
            self._pending[frame_id] = future
            packet = TransmitPacket(frame_id, XBee64BitAddress(destination), XBee16BitAddress.UNKNOWN_ADDRESS,
                                    0, 0, rf_data=data)
            try:
                # one writer thread: digi-xbee does not lock the port, and frames must not interleave
                await self._loop.run_in_executor(self._writer, device.send_packet, packet)
                self._stats.sent += 1
            except Exception as exc:  # noqa: BLE001 - the port failed under the write
                self._pending.pop(frame_id, None)
                self._stats.dropped_tx += 1
                if self._device is device:
                    await self._detach()
                raise _Down(f"xbee write failed: {exc}") from None
        except BaseException:
            window.release()
            raise
        status = self._status(device, destination, data, frame_id, future, window)
        if wait:
            return await status
        task = self._loop.create_task(status)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return None

    async def _status(self, device, destination: bytes, data: bytes, frame_id: int, future: asyncio.Future,
                      window: asyncio.Semaphore) -> int | None:
        """The transmit status of a written packet (None if none came in time), counted."""
        try:
            result = await asyncio.wait_for(future, self.config.tx_timeout_s)
        except asyncio.TimeoutError:
            result = None
        finally:
            self._pending.pop(frame_id, None)
            window.release()
        if result is None:
            self._silent += 1
            if self._silent >= _SILENT_LIMIT and self._device is device:
                log.warning("xbee on %s gave no transmit status %d times running", self.config.port, self._silent)
                await self._detach()  # the supervisor reopens it
        else:
            self._silent = 0
        unicast = destination != BROADCAST_ADDRESS
        status, mac_retries = result if result is not None else (None, 0)
        if status is not None and status not in _NOT_ON_AIR:
            self._stats.air_time_s += air_time(len(data), self.config.bitrate, unicast, 1 + mac_retries)
        if status != TX_SUCCESS:
            self._stats.tx_failures += 1
        if status is not None:
            self._stats.statuses[status] = self._stats.statuses.get(status, 0) + 1
        return status

    async def publish(self, key: str, payload: bytes) -> None:
        kind, ident = parse_key(self.keys, key)
        destination = BROADCAST_ADDRESS
        if kind in ADDRESSED_KINDS:
            destination = self._book.get((_KIND_KEYS[kind][0], ident), BROADCAST_ADDRESS)
        try:
            # a publish is not answered: its transmit status is counted, not waited for (a
            # round's queries to several neighbours go out back to back, not one airtime apart)
            await self._transmit(destination, encode_air(Role.PUBLISH, kind, ident, payload), wait=False)
        except _Down as exc:
            raise TransportError(str(exc)) from None

    async def _send_reply(self, destination: bytes, data: bytes) -> None:
        for attempt in range(self.config.retries + 1):
            if attempt:
                self._stats.retries += 1
            try:
                if await self._transmit(destination, data) == TX_SUCCESS:
                    return
            except (_Down, TransportError) as exc:
                log.debug("reply to %s not sent: %s", destination.hex(), exc)
                return

    # -------------------------------------------------------------- subscribe, serve, request

    def subscribe(self, key: str, callback: Callback) -> Closeable:
        entry = (key, callback)
        self._subs.append(entry)
        return _Subscription(self._subs, entry)

    def serve(self, key: str, handler: Handler) -> Closeable:
        parse_key(self.keys, key)  # refuse at once a key the radio cannot carry
        entry = (key, handler)
        self._handlers.append(entry)
        return _Subscription(self._handlers, entry)

    async def request(self, key: str, payload: bytes, timeout: float) -> list[Reply]:
        """Replies within `timeout`. A request for one member ends with that member's last reply;
        a wildcard request (`vehicle/*/order`) is broadcast and gathers replies until `timeout`."""
        kind, ident = parse_key(self.keys, key, wildcard=True)
        member = (_KIND_KEYS[kind][0], ident)
        destination = self._book.get(member) if ident != WILDCARD_ID else None
        token = self._next_token()
        outstanding = _Outstanding(gather=ident == WILDCARD_ID, member=member)
        self._requests[token] = outstanding
        data = encode_air(Role.REQUEST, kind, ident, payload, token)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        attempts = self.config.retries + 1
        try:
            for attempt in range(attempts):
                if attempt:
                    self._stats.retries += 1
                try_end = loop.time() + (deadline - loop.time()) / (attempts - attempt)
                try:
                    status = await self._transmit(destination or BROADCAST_ADDRESS, data)
                except _Down:
                    return list(outstanding.replies)
                if status != TX_SUCCESS:
                    if destination is not None and member not in self._static:
                        destination = None  # a learned address that does not answer: ask everyone
                    # the module says it did not arrive: ask again soon, not at the end of the share
                    try_end = min(try_end, loop.time() + _RETRY_PAUSE_S * (attempt + 1))
                if await wait_event(outstanding.done, try_end - loop.time()) or outstanding.replies:
                    break  # finished, or answered and more may follow: no need to ask again
            await wait_event(outstanding.done, deadline - loop.time())
            return list(outstanding.replies)
        finally:
            del self._requests[token]

    def _next_token(self) -> int:
        for _ in range(256):
            self._token = (self._token + 1) & 0xFF
            if self._token not in self._requests:
                return self._token
        raise TransportError("256 requests in flight on the XBee transport")

    async def _answer(self, source: bytes, frame: AirFrame, key: str, broadcast: bool) -> None:
        memo = (source, frame.token, hashlib.blake2b(frame.payload, digest_size=16).digest())
        self._forget_old()
        if memo in self._answered:
            self._stats.duplicates += 1
            _, replies = self._answered[memo]
            for data in replies or ():  # None: the first copy is still being answered
                await self._send_reply(source, data)
            return
        handlers = [h for expr, h in list(self._handlers) if key_intersects(expr, key)]
        if not handlers:
            self._stats.dropped_rx += 1
            if not broadcast:  # tell the requester at once that nobody here serves the key
                await self._send_reply(source, encode_air(Role.END, frame.kind, frame.id, b"", frame.token))
            return
        self._stats.received += 1
        self._answered[memo] = (time.monotonic(), None)
        replies: list[Reply] = []
        for handler in handlers:
            try:
                reply = await handler(key, frame.payload)
            except Exception:  # noqa: BLE001 - a handler bug must not kill the transport
                log.exception("request handler for %s failed", key)
                reply = None
            if reply is not None:
                replies.append(reply)
        out = []
        for i, reply in enumerate(replies):
            last = i == len(replies) - 1
            role = (Role.REPLY_LAST if last else Role.REPLY) if reply.ok else \
                (Role.REPLY_ERROR_LAST if last else Role.REPLY_ERROR)
            out.append(encode_air(role, frame.kind, frame.id, reply.payload, frame.token))
        if not out and frame.id != WILDCARD_ID:
            out.append(encode_air(Role.END, frame.kind, frame.id, b"", frame.token))
        self._answered[memo] = (time.monotonic(), out)
        for data in out:
            await self._send_reply(source, data)

    def _forget_old(self) -> None:
        now = time.monotonic()
        while self._answered and (len(self._answered) > _REMEMBER or
                                  next(iter(self._answered.values()))[0] < now - _REMEMBER_S):
            self._answered.popitem(last=False)

    def _spawn(self, coro) -> None:
        task = self._loop.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)


def _digimesh(port: str, baud: int, timeout: float) -> DigiMeshDevice:
    return DigiMeshDevice(port, baud, _sync_ops_timeout=timeout)


def _read_settings(device) -> ModuleSettings:
    def number(command: str) -> int | None:
        try:
            value = device.get_parameter(command, apply=False)
        except (ATCommandException, TimeoutException):
            return None
        return int.from_bytes(bytes(value), "big") if value else None

    np = number("NP")
    if np is None:
        raise ModuleRefused(f"xbee {device.get_64bit_addr()} did not report NP (its maximum payload)")
    return ModuleSettings(
        address=str(device.get_64bit_addr()), node_id=device.get_node_id() or "",
        hardware=device.get_hardware_version().code, firmware=bytes(device.get_firmware_version()).hex().upper(),
        np=np, network_id=number("ID"), channel=number("CH"), encryption=number("EE"), hops=number("NH"),
    )


def _close_quietly(device) -> None:
    try:
        device.close()
    except Exception:  # noqa: BLE001 - the port may be gone already
        log.debug("closing the xbee device failed", exc_info=True)


def _hex(value: int | None) -> str:
    return "?" if value is None else f"0x{value:X}"
