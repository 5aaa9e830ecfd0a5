"""`sightlink-sim radio`: a network of emulated XBee 3 (DigiMesh) modules on pseudo-terminals.

Each module is a pseudo-terminal that speaks the XBee API frame protocol (AP=1, unescaped)
well enough for digi-xbee to open it and send through it:

    0x08 / 0x09 AT command  → 0x88 response from the module's parameter table (unknown: status 2;
                              a parameter value given sets it)
    0x10 transmit request   → 0x8B transmit status, and 0x90 receive packets at the modules
                              the frame reaches (broadcast: all in reach; unicast: the addressee)

Every answer leaves at least 1 ms after its request: digi-xbee can miss an answer that comes
back at once (PLATFORM-NOTES).

Delivery follows the world. Modules reach each other iff their positions are known and the link
model grants a link: `los` — line of sight in the world (`planning.visibility`) within
`--range`; `logdistance` — the link budget of `planning.linkmodel`. Without `--world` and
`--range` every module reaches every other. One hop only (like DigiMesh with NH=1): the fleet's
protocol relays by itself. Each attempt is lost with probability `--loss`; a unicast is tried
`1 + --mac-retries` times before its status reports failure (0x21); its acknowledgement may be
lost too (same rate), so a unicast can arrive although its status says it failed. Modules share one channel:
frames go on air one after another, each taking `comms.xbee_transport.air_time` at `--bitrate`;
a backlog beyond `--backlog` seconds is refused with status 0x32. A frame arrives `--latency`
seconds after its air time ends.

Positions: a module's position is, in order of precedence, fixed by `--at I=X,Y`; or read from a
trace file (`t,kind,id,x,y` rows, t in seconds since the start, kind `vehicle` or `unit`;
linear interpolation between rows) for the member the module belongs to; or the latest one the
member reported itself in the state or beacon frames that went through the module (decoded with
`comms.codec`). A module belongs to the member whose frames it sent, or to the one `--bind
I=vehicle:3` names.

Observation: `--tap FILE` appends one line per transmitted frame (seconds since the start, the
sending module, the payload in hex), for a simulation that watches the radio traffic itself.

Ports: `--dir DIR` makes DIR/xbee0 … DIR/xbee<N-1> symbolic links to the pseudo-terminals; the
first line on stdout is JSON {"modules": [{"module", "port", "address", "np"}, ...]}; on SIGINT or
SIGTERM a last line reports the counters. In a test, `RadioThread` runs the same network in a
thread and can unplug a module (the port vanishes and comes back as a new pseudo-terminal).

Complexity: per transmitted frame, one link-model evaluation from the sender to the N−1 other
modules (O(N·E) for E world edges).
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import csv
import io
import json
import logging
import math
import os
import random
import signal
import struct
import sys
import tempfile
import threading
import tty
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from comms import codec
from comms.codec import HEADER_SIZE, SIG_SIZE, Frame
from comms.messages import UnitBeacon, VehicleState
from comms.xbee_transport import (
    Fragments,
    BROADCAST_ADDRESS, KEY_KINDS, DEFAULT_BITRATE, TX_NETWORK_ACK_FAILURE, TX_PAYLOAD_TOO_LARGE, TX_RESOURCE_ERROR,
    TX_ROUTE_NOT_FOUND, TX_SUCCESS, Role, air_time, decode_air,
)
from planning.errors import SightlinkError
from planning.inputs import read_text
from planning.linkmodel import LinkModel, link_costs
from planning.loaders import load_world
from planning.world import World

log = logging.getLogger(__name__)

#: air kinds whose frames speak for the module's own member (states, beacons)
_OWN_KINDS = frozenset({KEY_KINDS[("vehicle", "state")], KEY_KINDS[("unit", "beacon")]})

#: high word of every emulated module's 64-bit address (Digi's OUI block)
ADDRESS_HIGH = 0x0013A200
#: low word of module 0; module i has ADDRESS_LOW + i
ADDRESS_LOW = 0x41000000
#: NP of an XBee 3 DigiMesh module without encryption
DEFAULT_NP = 73
MIN_GAP_S = 0.001
_OUT_LIMIT = 1 << 16  # bytes queued for a module that does not read: further frames are dropped

Member = tuple[str, int]  # ("vehicle" | "unit", id)


def module_address(index: int) -> int:
    return (ADDRESS_HIGH << 32) | (ADDRESS_LOW + index)


def api_frame(data: bytes) -> bytes:
    """`data` in unescaped API framing: 0x7E, length, data, checksum."""
    return b"\x7e" + struct.pack(">H", len(data)) + data + bytes([0xFF - (sum(data) & 0xFF)])


# ------------------------------------------------------------------ configuration


#: a trace of a long mission at 0.5 s per row and member stays far below this
MAX_TRACE_BYTES = 256 * 1024 * 1024


@dataclass(frozen=True)
class Trace:
    """Positions of fleet members over time, from rows (t, kind, id, x, y)."""

    tracks: dict[Member, tuple[np.ndarray, np.ndarray]]

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Trace":
        """Read a trace file (regular file, UTF-8, at most MAX_TRACE_BYTES)."""
        rows: dict[Member, list[tuple[float, float, float]]] = {}
        text = read_text(path, what="trace", max_bytes=MAX_TRACE_BYTES)
        try:
            for n, row in enumerate(csv.reader(io.StringIO(text, newline="")), 1):
                if not row or row[0].strip().startswith("#") or (n == 1 and row[0].strip() == "t"):
                    continue
                if len(row) != 5:
                    raise SightlinkError(f"{path}:{n}: expected t,kind,id,x,y, got {len(row)} fields")
                t, kind, ident, x, y = (c.strip() for c in row)
                if kind not in ("vehicle", "unit"):
                    raise SightlinkError(f"{path}:{n}: kind must be vehicle or unit, got {kind!r}")
                try:
                    values = float(t), float(x), float(y)
                    member = (kind, int(ident))
                except ValueError:
                    raise SightlinkError(f"{path}:{n}: t, x, y must be numbers and id a whole number") from None
                if not all(math.isfinite(v) for v in values):
                    raise SightlinkError(f"{path}:{n}: t, x, y must be finite")
                rows.setdefault(member, []).append(values)
        except csv.Error as exc:
            raise SightlinkError(f"{path}: not a CSV trace ({exc})") from None
        if not rows:
            raise SightlinkError(f"{path}: no trace rows")
        tracks = {}
        for member, values in rows.items():
            values.sort()
            arr = np.array(values)
            tracks[member] = (arr[:, 0], arr[:, 1:])
        return cls(tracks)

    def position(self, member: Member, t: float) -> tuple[float, float] | None:
        track = self.tracks.get(member)
        if track is None:
            return None
        times, xy = track
        return float(np.interp(t, times, xy[:, 0])), float(np.interp(t, times, xy[:, 1]))


@dataclass(frozen=True)
class RadioConfig:
    """The emulated network (see the module docstring for each knob)."""

    modules: int = 2
    world: World | None = None
    link: str = "los"  # "los" or "logdistance"
    range: float | None = None
    loss: float = 0.0
    latency_s: float = 0.002
    bitrate: int = DEFAULT_BITRATE
    mac_retries: int = 0
    backlog_s: float = 1.0
    np: int = DEFAULT_NP
    np_of: dict[int, int] = field(default_factory=dict)
    at: dict[int, tuple[float, float]] = field(default_factory=dict)
    bind: dict[int, Member] = field(default_factory=dict)
    trace: Trace | None = None
    directory: str | None = None
    seed: int | None = None
    tap: str | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.modules <= 256:
            raise SightlinkError(f"--modules must be in 1..256, got {self.modules}")
        if not 0.0 <= self.loss < 1.0:
            raise SightlinkError(f"--loss must be in [0, 1), got {self.loss}")
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise SightlinkError(f"--latency must be >= 0 seconds, got {self.latency_s}")
        if self.bitrate <= 0 or self.mac_retries < 0 or not self.backlog_s > 0:
            raise SightlinkError("--bitrate and --backlog must be > 0 and --mac-retries >= 0")
        for i, np_ in {None: self.np, **self.np_of}.items():
            if not 1 <= np_ <= 0xFFFF:
                raise SightlinkError(f"NP must be in 1..65535, got {np_}")
        for i in (*self.np_of, *self.at, *self.bind):
            if not 0 <= i < self.modules:
                raise SightlinkError(f"module {i} does not exist (modules 0..{self.modules - 1})")
        if self.link not in ("los", "logdistance"):
            raise SightlinkError(f"--link must be los or logdistance, got {self.link!r}")
        if self.range is not None and not (math.isfinite(self.range) and self.range > 0):
            raise SightlinkError(f"--range must be > 0, got {self.range}")
        if self.link == "logdistance" and self.world is None:
            raise SightlinkError("--link logdistance needs a --world")

    @property
    def geometric(self) -> bool:
        return self.world is not None or self.range is not None


# ------------------------------------------------------------------ the modules


class Module:
    """One emulated XBee: a pseudo-terminal, a parameter table and a place in the world."""

    def __init__(self, index: int, np_: int, link_dir: Path) -> None:
        self.index = index
        self.address = module_address(index)
        self.link = link_dir / f"xbee{index}"
        self.params: dict[str, bytes] = {
            "AP": b"\x01", "HV": b"\x42\x47", "VR": b"\x30\x0b", "SH": struct.pack(">I", ADDRESS_HIGH),
            "SL": struct.pack(">I", ADDRESS_LOW + index), "NI": f"radio{index}".encode(), "CE": b"\x00",
            "NP": struct.pack(">H", np_), "ID": b"\x7f\xff", "CH": b"\x0c", "EE": b"\x00", "NH": b"\x01",
            "MT": b"\x00", "BD": b"\x07", "MY": b"\xff\xfe", "AI": b"\x00",
        }
        self.master: int | None = None
        self.slave: int | None = None
        self.rx = bytearray()
        self.out = bytearray()
        self.member: Member | None = None
        self.reported: tuple[float, float] | None = None
        self.frozen_until = -math.inf

    @property
    def np(self) -> int:
        return int.from_bytes(self.params["NP"], "big")

    @property
    def up(self) -> bool:
        return self.master is not None

    def plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        self.rx.clear()
        self.out.clear()
        tmp = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.link)  # atomic: the port is never half there

    def unplug(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        for fd in (self.master, self.slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = None


@dataclass
class RadioStats:
    transmitted: int = 0  # transmit requests accepted
    delivered: int = 0  # receive packets written to a module
    lost: int = 0  # deliveries lost to the loss rate
    out_of_reach: int = 0  # deliveries the world prevented
    failed: int = 0  # unicast transmissions whose status reported failure
    congested: int = 0  # refused for the backlog
    too_large: int = 0
    overruns: int = 0  # frames dropped at a module that did not read its port
    air_time_s: float = 0.0
    at_commands: Counter = field(default_factory=Counter)

    def to_json(self) -> dict:
        out = dict(self.__dict__)
        out["at_commands"] = dict(self.at_commands)
        return out


class RadioNetwork:
    """The emulated modules and the channel between them, run by one asyncio loop."""

    def __init__(self, config: RadioConfig) -> None:
        self.config = config
        self._tmp = None
        if config.directory is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="sightlink-radio-")
            self.directory = Path(self._tmp.name)
        else:
            self.directory = Path(config.directory)
            self.directory.mkdir(parents=True, exist_ok=True)
        self.modules = [Module(i, config.np_of.get(i, config.np), self.directory) for i in range(config.modules)]
        for i, member in config.bind.items():
            self.modules[i].member = member
        self.stats = RadioStats()
        self._rng = random.Random(config.seed)
        self._model = LinkModel(kind=config.link, range=config.range) if config.world is not None else None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._t0 = 0.0
        self._channel_free = 0.0
        self._tap = None

    # -------------------------------------------------------------- life cycle

    def start(self) -> None:
        """Create the pseudo-terminals; call from the loop that will run the network."""
        self._loop = asyncio.get_running_loop()
        self._t0 = self._loop.time()
        if self.config.tap is not None:
            self._tap = open(self.config.tap, "a", buffering=1)  # line-buffered: read while it runs
        for module in self.modules:
            self._plug(module)

    def stop(self) -> None:
        for module in self.modules:
            self._unplug(module)
        if self._tap is not None:
            self._tap.close()
            self._tap = None
        if self._tmp is not None:
            self._tmp.cleanup()

    def describe(self) -> list[dict]:
        return [{"module": m.index, "port": str(m.link), "address": f"{m.address:016X}", "np": m.np}
                for m in self.modules]

    def _plug(self, module: Module) -> None:
        module.plug()
        self._loop.add_reader(module.master, self._readable, module)

    def _unplug(self, module: Module) -> None:
        if module.master is not None:
            self._loop.remove_reader(module.master)
            self._loop.remove_writer(module.master)
        module.unplug()

    def unplug(self, index: int, down_s: float | None = None) -> None:
        """The module's port vanishes; with `down_s` it comes back after that many seconds."""
        module = self.modules[index]
        self._unplug(module)
        if down_s is not None:
            self._loop.call_later(down_s, self._plug, module)

    def place(self, index: int, x: float, y: float) -> None:
        self.modules[index].reported = (float(x), float(y))

    def freeze(self, index: int, seconds: float) -> None:
        """The module ignores its serial port for `seconds` (a hung module: the port stays)."""
        self.modules[index].frozen_until = self._loop.time() + seconds

    # -------------------------------------------------------------- serial side

    def _readable(self, module: Module) -> None:
        try:
            chunk = os.read(module.master, 4096)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk or self._loop.time() < module.frozen_until:
            return
        module.rx += chunk
        while True:
            start = module.rx.find(b"\x7e")
            if start < 0:
                module.rx.clear()
                return
            del module.rx[:start]
            if len(module.rx) < 4:
                return
            (length,) = struct.unpack_from(">H", module.rx, 1)
            if len(module.rx) < 4 + length:
                return
            data = bytes(module.rx[3:3 + length])
            checksum = module.rx[3 + length]
            del module.rx[:4 + length]
            if (sum(data) + checksum) & 0xFF != 0xFF or not data:
                log.debug("module %d: bad checksum", module.index)
                continue
            self._handle(module, data)

    def _write(self, module: Module, data: bytes) -> None:
        if module.master is None:
            return
        frame = api_frame(data)
        if len(module.out) + len(frame) > _OUT_LIMIT:
            self.stats.overruns += 1
            return
        was_empty = not module.out
        module.out += frame
        if was_empty:
            self._flush(module)

    def _flush(self, module: Module) -> None:
        if module.master is None:
            return
        try:
            n = os.write(module.master, module.out)
        except BlockingIOError:
            n = 0
        except OSError:
            module.out.clear()
            return
        del module.out[:n]
        if module.out:
            self._loop.add_writer(module.master, self._flush, module)
        else:
            self._loop.remove_writer(module.master)

    def _later(self, at: float, module: Module, data: bytes) -> None:
        """Write `data` to `module` at loop time `at` (never sooner than MIN_GAP_S from now)."""
        self._loop.call_at(max(at, self._loop.time() + MIN_GAP_S), self._write, module, data)

    # -------------------------------------------------------------- API frames

    def _handle(self, module: Module, data: bytes) -> None:
        kind = data[0]
        if kind in (0x08, 0x09) and len(data) >= 4:
            self._at(module, data)
        elif kind == 0x10 and len(data) >= 14:
            self._transmit(module, data)
        else:
            log.debug("module %d: API frame 0x%02X not emulated", module.index, kind)

    def _at(self, module: Module, data: bytes) -> None:
        frame_id, command, value = data[1], data[2:4].decode("ascii", "replace"), data[4:]
        self.stats.at_commands[command] += 1
        status, answer = 0, b""
        if command in ("WR", "AC", "FR"):
            pass
        elif command not in module.params:
            status = 2  # invalid command
        elif value:
            module.params[command] = bytes(value)
        else:
            answer = module.params[command]
        if frame_id:
            self._later(0.0, module, bytes([0x88, frame_id]) + data[2:4] + bytes([status]) + answer)

    def _transmit(self, sender: Module, data: bytes) -> None:
        loop = self._loop
        now = loop.time()
        frame_id, destination, payload = data[1], data[2:10], data[14:]

        def status(at: float, code: int, attempts: int = 1) -> None:
            if frame_id:
                self._later(at, sender, bytes([0x8B, frame_id, 0xFF, 0xFE, max(attempts - 1, 0), code, 0x00]))

        if len(payload) > sender.np:
            self.stats.too_large += 1
            status(now, TX_PAYLOAD_TOO_LARGE)
            return
        start = max(now, self._channel_free)
        if start - now > self.config.backlog_s:
            self.stats.congested += 1
            status(now, TX_RESOURCE_ERROR)
            return
        self.stats.transmitted += 1
        if self._tap is not None:
            self._tap.write(f"{now - self._t0:.4f} {sender.index} {payload.hex()}\n")
        self._sniff(sender, payload)
        broadcast = destination == BROADCAST_ADDRESS
        target = int.from_bytes(destination, "big")
        receivers = [m for m in self.modules if m is not sender and (broadcast or m.address == target)]
        reach = self._reach(sender, receivers)
        size = len(payload)
        if broadcast:
            end = start + air_time(size, self.config.bitrate)
            for module, ok in zip(receivers, reach):
                self._deliver(sender, module, payload, ok, end, broadcast=True)
            status(end, TX_SUCCESS)
        elif not receivers:
            end = start + air_time(size, self.config.bitrate)
            status(end, TX_ROUTE_NOT_FOUND)
        else:
            # each attempt: the data may be lost, and so may its acknowledgement (then the data
            # arrived but the sender does not know, and the layer above sends it again)
            receiver, attempts, arrived, acked = receivers[0], 0, False, False
            while attempts < 1 + self.config.mac_retries and not acked:
                attempts += 1
                if bool(reach[0]) and receiver.up and self._rng.random() >= self.config.loss:
                    arrived = True  # the receiving MAC drops repeats of one frame
                    acked = self._rng.random() >= self.config.loss
            end = start + air_time(size, self.config.bitrate, unicast=True, attempts=attempts)
            if arrived:
                self._deliver(sender, receiver, payload, True, end, broadcast=False)
            if acked:
                status(end, TX_SUCCESS, attempts)
            else:
                self.stats.failed += 1
                if not reach[0]:
                    self.stats.out_of_reach += 1
                else:
                    self.stats.lost += 1
                status(end, TX_NETWORK_ACK_FAILURE, attempts)
        self._channel_free = end
        self.stats.air_time_s += end - start

    def _deliver(self, sender: Module, receiver: Module, payload: bytes, reachable: bool, end: float,
                 broadcast: bool) -> None:
        if not reachable:
            self.stats.out_of_reach += 1
            return
        if broadcast and self._rng.random() < self.config.loss:
            self.stats.lost += 1
            return
        if not receiver.up:
            return
        self.stats.delivered += 1
        options = 0x02 if broadcast else 0x01
        packet = bytes([0x90]) + struct.pack(">Q", sender.address) + b"\xff\xfe" + bytes([options]) + payload
        self._later(end + self.config.latency_s, receiver, packet)

    # -------------------------------------------------------------- the world

    def _sniff(self, module: Module, payload: bytes) -> None:
        """Learn where a member is, and which module is its, from its own state or beacon."""
        if Fragments.is_fragment(payload):
            # the first fragment of a state or beacon holds its whole body (the signature
            # follows): read it from there, so the position is known before the fragment flies
            if len(payload) < 2 or payload[1] >> 4 != 0:
                return
            air = decode_air(payload[2:])
            candidates = range(len(air.payload), HEADER_SIZE, -1) if air is not None else ()
        else:
            air = decode_air(payload)
            candidates = (len(air.payload) - SIG_SIZE,) if air is not None else ()
        if air is None or air.role != Role.PUBLISH or air.kind not in _OWN_KINDS:
            return  # a relayed beacon speaks for a unit, not for the module that sends it
        frame = next((f for n in candidates if isinstance(f := codec.decode(air.payload[:n]), Frame)), None)
        if frame is None:
            return
        message = frame.message
        if isinstance(message, VehicleState):
            module.member, module.reported = ("vehicle", message.vehicle_id), (message.x, message.y)
        elif isinstance(message, UnitBeacon):
            module.member, module.reported = ("unit", message.unit_id), (message.x, message.y)

    def position(self, module: Module) -> tuple[float, float] | None:
        fixed = self.config.at.get(module.index)
        if fixed is not None:
            return fixed
        trace = self.config.trace
        if trace is not None and module.member is not None:
            t = (self._loop.time() - self._t0) if self._loop is not None else 0.0
            traced = trace.position(module.member, t)
            if traced is not None:
                return traced
        return module.reported

    def _reach(self, sender: Module, receivers: list[Module]) -> list[bool]:
        cfg = self.config
        if not cfg.geometric:
            return [True] * len(receivers)
        p = self.position(sender)
        spots = [self.position(m) for m in receivers]
        known = [i for i, q in enumerate(spots) if q is not None]
        out = [False] * len(receivers)
        if p is None or not known:
            return out
        B = np.array([spots[i] for i in known], dtype=float)
        A = np.broadcast_to(np.array(p, dtype=float), B.shape)
        if cfg.world is None:
            ok = np.hypot(*(B - A).T) < cfg.range
        else:
            ok = np.isfinite(link_costs(cfg.world, self._model, A, B))
        for i, good in zip(known, ok):
            out[i] = bool(good)
        return out


# ------------------------------------------------------------------ running it


class RadioThread:
    """A RadioNetwork in a thread of its own (for tests and benchmarks):

        with RadioThread(RadioConfig(modules=3)) as radio:
            port = radio.ports[0]
    """

    def __init__(self, config: RadioConfig) -> None:
        self.network = RadioNetwork(config)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="radio", daemon=True)

    @property
    def ports(self) -> list[str]:
        return [str(m.link) for m in self.network.modules]

    @property
    def addresses(self) -> list[str]:
        return [f"{m.address:016X}" for m in self.network.modules]

    def call(self, fn, *args):
        """Run `fn(*args)` in the network's loop and return its result."""
        async def run():
            return fn(*args)
        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(10)

    def unplug(self, index: int, down_s: float | None = None) -> None:
        self.call(self.network.unplug, index, down_s)

    def place(self, index: int, x: float, y: float) -> None:
        self.call(self.network.place, index, x, y)

    def freeze(self, index: int, seconds: float) -> None:
        self.call(self.network.freeze, index, seconds)

    def stats(self) -> RadioStats:
        return self.call(lambda: RadioStats(**{**self.network.stats.__dict__,
                                               "at_commands": Counter(self.network.stats.at_commands)}))

    def __enter__(self) -> "RadioThread":
        self._thread.start()
        self.call(self.network.start)
        return self

    def __exit__(self, *exc) -> None:
        self.call(self.network.stop)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)
        self._loop.close()


async def serve(config: RadioConfig, out=sys.stdout) -> RadioStats:
    """Run the network until SIGINT or SIGTERM; print the modules first and the counters last."""
    network = RadioNetwork(config)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    network.start()
    try:
        print(json.dumps({"modules": network.describe()}), file=out, flush=True)
        await stop.wait()
    finally:
        network.stop()
    print(json.dumps({"stats": network.stats.to_json()}), file=out, flush=True)
    return network.stats


def _indexed(text: str, what: str) -> tuple[int, str]:
    index, sep, value = text.partition("=")
    if not sep or not index.strip().isdigit():
        raise SightlinkError(f"{what}: expected I=VALUE (I a module number), got {text!r}")
    return int(index), value.strip()


def _config(args: argparse.Namespace) -> RadioConfig:
    at, bind, np_of = {}, {}, {}
    for text in args.at or ():
        i, value = _indexed(text, "--at")
        try:
            x, y = (float(v) for v in value.split(","))
        except ValueError:
            raise SightlinkError(f"--at: expected I=X,Y, got {text!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise SightlinkError(f"--at: the position must be finite, got {text!r}")
        at[i] = (x, y)
    for text in args.bind or ():
        i, value = _indexed(text, "--bind")
        kind, _, ident = value.partition(":")
        if kind not in ("vehicle", "unit") or not ident.isdigit():
            raise SightlinkError(f"--bind: expected I=vehicle:ID or I=unit:ID, got {text!r}")
        bind[i] = (kind, int(ident))
    for text in args.np_of or ():
        i, value = _indexed(text, "--np-of")
        if not value.isdigit():
            raise SightlinkError(f"--np-of: expected I=BYTES, got {text!r}")
        np_of[i] = int(value)
    world = load_world(args.world) if args.world else None
    trace = Trace.load(args.trace) if args.trace else None
    return RadioConfig(modules=args.modules, world=world, link=args.link, range=args.range, loss=args.loss,
                       latency_s=args.latency, bitrate=args.bitrate, mac_retries=args.mac_retries,
                       backlog_s=args.backlog, np=args.np, np_of=np_of, at=at, bind=bind, trace=trace,
                       directory=args.dir, seed=args.seed, tap=args.tap)


def _run(args: argparse.Namespace) -> int:
    config = _config(args)
    asyncio.run(serve(config))
    return 0


def register(sub) -> None:
    p = sub.add_parser("radio", help="emulate N XBee 3 DigiMesh modules on pseudo-terminals",
                       description="Emulated XBee modules whose frames travel as the world allows.")
    p.add_argument("--modules", "-n", type=int, default=2, help="number of modules (default 2)")
    p.add_argument("--dir", help="directory for the port links xbee0..xbeeN-1 (default: a temporary one)")
    p.add_argument("--world", help="world (built-in name or file); without it and --range all modules reach all")
    p.add_argument("--link", choices=("los", "logdistance"), default="los",
                   help="reach by line of sight within --range, or by the logdistance link budget")
    p.add_argument("--range", type=float, help="longest link, metres")
    p.add_argument("--loss", type=float, default=0.0, help="probability that one transmission is lost")
    p.add_argument("--latency", type=float, default=0.002, help="seconds from the end of air time to arrival")
    p.add_argument("--bitrate", type=int, default=DEFAULT_BITRATE, help="RF data rate, bit/s (default 250000)")
    p.add_argument("--mac-retries", type=int, default=0, help="extra attempts of a unicast before it fails")
    p.add_argument("--backlog", type=float, default=1.0, help="seconds of queued air time before refusing")
    p.add_argument("--np", type=int, default=DEFAULT_NP, help=f"NP of every module (default {DEFAULT_NP})")
    p.add_argument("--np-of", action="append", metavar="I=BYTES", help="NP of module I")
    p.add_argument("--at", action="append", metavar="I=X,Y", help="fixed position of module I")
    p.add_argument("--bind", action="append", metavar="I=KIND:ID", help="module I belongs to vehicle:ID or unit:ID")
    p.add_argument("--trace", help="CSV of t,kind,id,x,y rows: where fleet members are over time")
    p.add_argument("--seed", type=int, help="seed of the loss draws")
    p.add_argument("--tap", metavar="FILE",
                   help="append every frame transmitted to FILE, one line each: seconds since the start, "
                        "sending module, payload in hex (an observer's copy, as a sniffer would take it)")
    p.set_defaults(handler=_run)
